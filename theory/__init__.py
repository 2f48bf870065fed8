"""Numerical checks of the AEQ paper's analysis with synthetic estimators, independent of any RL run.

- theory.familiarity: Eq. 10 familiarity in a simulated FIFO buffer (Theorem 1, Fig. 4).
- theory.bias: Monte-Carlo update bias of target operators (Eq. 4, 5, 9, 12; Theorem 2, Eq. 13).
- theory.tables / `python -m theory`: the checks as tables with tolerances and verdicts.
"""
