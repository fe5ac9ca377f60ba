"""Policies that need no training: the paper's QP allocation and position-tracking controller."""

from baselines.qp import AllocationQP, QPError, SolverFailedError, UnknownSolverError
from baselines.qp_controller import PAPER_GAINS, DecentralizedQPController, QPController

__all__ = [
    "PAPER_GAINS",
    "AllocationQP",
    "DecentralizedQPController",
    "QPController",
    "QPError",
    "SolverFailedError",
    "UnknownSolverError",
]
