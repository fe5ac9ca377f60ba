"""Policies that need no training: the paper's QP allocation and position-tracking controller,
the same with a predictor for delayed actions, and with a new formation once a robot stops."""

from baselines.failover import FailoverQPController
from baselines.predictor import PredictorQPController
from baselines.qp import AllocationQP, QPError, SolverFailedError, UnknownSolverError
from baselines.qp_controller import PAPER_GAINS, DecentralizedQPController, QPController

__all__ = [
    "PAPER_GAINS",
    "AllocationQP",
    "DecentralizedQPController",
    "FailoverQPController",
    "PredictorQPController",
    "QPController",
    "QPError",
    "SolverFailedError",
    "UnknownSolverError",
]
