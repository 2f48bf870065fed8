"""The exact state of a MuJoCo simulator: what the bias measurement restores a replayed state with."""
import mujoco
import numpy as np

# What restores a MuJoCo simulator to the state it had when an observation was taken. qpos and qvel alone are
# not enough: the constraint solver warm-starts from qacc_warmstart, and without it a restored Hopper or
# Walker2d misses the stored next observation in the last bits (up to 7e-14) on 3-8% of steps (tests check the
# restore reproduces it exactly). ACT covers models with activation dynamics (empty for the paper's tasks).
SIM_STATE = (mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_ACT
             | mujoco.mjtState.mjSTATE_WARMSTART)


def has_sim_state(env):
    u = env.unwrapped
    return isinstance(getattr(u, "model", None), mujoco.MjModel) and isinstance(getattr(u, "data", None), mujoco.MjData)


def sim_state_size(env):
    return mujoco.mj_stateSize(env.unwrapped.model, SIM_STATE)


def get_sim_state(env):
    """The simulator state behind env's current observation, as float64 (exact)."""
    u = env.unwrapped
    out = np.empty(sim_state_size(env))
    mujoco.mj_getState(u.model, u.data, out, SIM_STATE)
    return out


def set_sim_state(env, state):
    u = env.unwrapped
    mujoco.mj_setState(u.model, u.data, np.asarray(state, dtype=np.float64), SIM_STATE)
    # recompute the derived quantities, as MujocoEnv.set_state does. (Ant and Humanoid still differ in the
    # first step's reward: gymnasium reads the body positions of the last substep's mj_forward before stepping,
    # which this recomputes at the state itself; the next observation is exact.)
    mujoco.mj_forward(u.model, u.data)
