"""Policies that need no training: the paper's QP allocation and position-tracking controller,
and the same with a predictor for delayed actions."""

from baselines.predictor import PredictorQPController
from baselines.qp import AllocationQP, QPError, SolverFailedError, UnknownSolverError
from baselines.qp_controller import PAPER_GAINS, DecentralizedQPController, QPController

__all__ = [
    "PAPER_GAINS",
    "AllocationQP",
    "DecentralizedQPController",
    "PredictorQPController",
    "QPController",
    "QPError",
    "SolverFailedError",
    "UnknownSolverError",
]
