"""The seeded training-time evaluations of a run (``evaluations.npz``, ``eval_log.csv``),
written the same way by every trainer."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from training.runs.files import atomic_write_bytes, atomic_write_text


class History:
    """The seeded evaluations of a run (``evaluations.npz``, ``eval_log.csv``): per
    evaluation its SB3 step count, every episode's return, length and mean tracking error,
    and the training wall time at it."""

    def __init__(self, out: Path, rows: int):
        self.out = out
        self.rows = rows  # SB3 steps per env-step
        self.timesteps: list[int] = []
        self.results: list[list[float]] = []
        self.lengths: list[list[int]] = []
        self.errors: list[list[float]] = []
        self.wall: list[float] = []

    def load(self, n_episodes: int) -> None:
        """Read a resumed run's log. Logs written before the tracking errors and wall times
        were recorded get NaN there; multi-mode logs of one entry per agent (``rows`` equal
        entries per episode, the team's) get one per episode."""
        import numpy as np

        path = self.out / "evaluations.npz"
        if not path.is_file():
            return
        with np.load(path, allow_pickle=False) as data:
            results, lengths = data["results"], data["ep_lengths"]
            if results.ndim == 2 and results.shape[1] == n_episodes * self.rows != n_episodes:
                results, lengths = results[:, :: self.rows], lengths[:, :: self.rows]
            self.timesteps = [int(t) for t in data["timesteps"]]
            self.results = [list(map(float, r)) for r in results]
            self.lengths = [list(map(int, n)) for n in lengths]
            n = len(self.timesteps)
            errors = data["tracking_error"] if "tracking_error" in data else np.full(results.shape, np.nan)  # fmt: skip
            self.errors = [list(map(float, e)) for e in errors]
            self.wall = list(map(float, data["wall_seconds"] if "wall_seconds" in data else [np.nan] * n))  # fmt: skip

    def truncate(self, sb3_steps: int) -> tuple[bool, float]:
        """Drop the evaluations after ``sb3_steps``. Returns whether the best one was
        dropped, and the best mean return kept."""
        import numpy as np

        means = [float(np.mean(r)) for r in self.results]
        best_dropped = bool(means) and self.timesteps[int(np.argmax(means))] > sb3_steps
        keep = [i for i, t in enumerate(self.timesteps) if t <= sb3_steps]
        for name in ("timesteps", "results", "lengths", "errors", "wall"):
            values = getattr(self, name)
            setattr(self, name, [values[i] for i in keep])
        kept = [means[i] for i in keep]
        return best_dropped, (max(kept) if kept and not best_dropped else -np.inf)

    def last_wall(self) -> float:
        """The wall time of the last evaluation kept (0 for none, or none recorded)."""
        import math

        return self.wall[-1] if self.wall and math.isfinite(self.wall[-1]) else 0.0

    def append(self, timestep: int, returns, lengths, errors, wall: float) -> None:
        self.timesteps.append(int(timestep))
        self.results.append([float(r) for r in returns])
        self.lengths.append([int(n) for n in lengths])
        self.errors.append([float(e) for e in errors])
        self.wall.append(float(wall))

    def write(self) -> None:
        import numpy as np

        buf = io.BytesIO()
        np.savez(
            buf,
            timesteps=np.asarray(self.timesteps, dtype=np.int64),
            results=np.asarray(self.results, dtype=np.float64),
            ep_lengths=np.asarray(self.lengths, dtype=np.int64),
            tracking_error=np.asarray(self.errors, dtype=np.float64),
            wall_seconds=np.asarray(self.wall, dtype=np.float64),
        )
        atomic_write_bytes(self.out / "evaluations.npz", buf.getvalue())
        text = io.StringIO()
        w = csv.writer(text, lineterminator="\n")
        w.writerow(["timesteps", "mean_return", "std_return", "mean_length", "env_steps",
                    "mean_tracking_error", "wall_seconds"])  # fmt: skip
        for t, r, n, e, wall in zip(self.timesteps, self.results, self.lengths, self.errors,
                                    self.wall, strict=True):  # fmt: skip
            w.writerow([t, float(np.mean(r)), float(np.std(r)), float(np.mean(n)),
                        t // self.rows, float(np.mean(e)), wall])  # fmt: skip
        atomic_write_text(self.out / "eval_log.csv", text.getvalue())
