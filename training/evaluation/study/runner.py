"""Running the study's jobs: on a local pool of processes or as Ray tasks, with a progress
line, one retry for a failed job, and a clean stop on SIGINT/SIGTERM.

Each job is a subprocess (``python -m training.<tool> ...``) with one torch thread. The local
backend starts at most ``lanes`` at a time, each in a session of its own, and forwards a stop
signal to them (a training run ends after its current step with its files written, as
``train_ppo`` does on its own): nothing is left running when the study ends. The Ray backend
runs each job as a task asking for one CPU, on whichever node has it; the task starts the same
subprocess there, so the package must be installed on every node, and the run folders and
logs are written by the node that runs the job: a cluster needs the study's folders on storage
every node (and the driver) mounts at the same path.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from training.runs.stop_signals import StopSignals

#: Attempts per job: a failed job is retried once, then reported with its log.
ATTEMPTS = 2
#: Environment of every job: one thread for torch and the BLAS libraries.
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def job_env() -> dict[str, str]:
    return {**os.environ, **THREAD_ENV}


def _command(argv: list[str]) -> list[str]:
    return [sys.executable, "-m", *argv]


def _child_setup() -> None:
    """In a job's process before it runs: the stop signals at their defaults and unblocked (a
    Ray worker's thread blocks and ignores them, and a child inherits both across exec, so a
    forwarded SIGINT would never arrive), and on Linux SIGTERM when the study's process dies,
    however it dies (a SIGKILL included), so that no job outlives the study."""
    stops = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, stops)
    for signum in stops:
        signal.signal(signum, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


_PREEXEC = _child_setup if os.name == "posix" else None


# ----------------------------------------------------------------------------- backends
class LocalBackend:
    """At most ``lanes`` jobs side by side on this machine."""

    name = "local"

    def __init__(self, lanes: int):
        self.lanes = lanes
        self.running: dict[str, tuple[subprocess.Popen, object, float]] = {}

    def capacity(self) -> int:
        return self.lanes - len(self.running)

    def submit(self, key: str, argv: list[str], log: Path) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        handle = log.open("w")
        proc = subprocess.Popen(_command(argv), stdout=handle, stderr=subprocess.STDOUT,
                                env=job_env(), start_new_session=True,
                                preexec_fn=_PREEXEC)  # fmt: skip
        self.running[key] = (proc, handle, time.perf_counter())

    def poll(self, timeout: float) -> list[tuple[str, int, float, str]]:
        """Finished jobs: ``(key, exit status, wall seconds, where)``."""
        time.sleep(timeout)
        done = []
        for key, (proc, handle, start) in list(self.running.items()):
            if proc.poll() is not None:
                handle.close()
                del self.running[key]
                done.append((key, proc.returncode, time.perf_counter() - start, "local"))
        return done

    def stop(self, signum: int) -> list[tuple[str, int, float, str]]:
        """Send ``signum`` to every running job and wait for each to end (its files written)."""
        for proc, _, _ in self.running.values():
            if proc.poll() is None:
                proc.send_signal(signum)
        done = []
        for key, (proc, handle, start) in list(self.running.items()):
            proc.wait()
            handle.close()
            done.append((key, proc.returncode, time.perf_counter() - start, "local"))
        self.running.clear()
        return done

    def close(self) -> None:
        for proc, handle, _ in self.running.values():  # only after an error in the driver
            if proc.poll() is None:
                proc.terminate()
                proc.wait()
            handle.close()
        self.running.clear()


def _ray_task(argv: list[str], log: str, env: dict, cwd: str, flag) -> tuple[int, float, str, str]:
    """One job on a Ray worker: the subprocess in the driver's working folder (which a
    cluster's nodes must have at the same path), its exit status, wall time, the node and the
    package version there. The study's stop reaches it through ``flag`` (an actor it polls):
    the signal is forwarded to the subprocess, which ends as it would on its own."""
    import ray

    import cotransport_env

    start = time.perf_counter()
    node = socket.gethostname()
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as handle:
        if not os.path.isdir(cwd):
            print(f"node {node} has no folder {cwd} (the study's working folder): a cluster "
                  "needs the study's folders on storage every node mounts at the same path",
                  file=handle)  # fmt: skip
            return 2, time.perf_counter() - start, node, cotransport_env.__version__
        proc = subprocess.Popen(_command(argv), stdout=handle, stderr=subprocess.STDOUT, env=env,
                                cwd=cwd, start_new_session=True, preexec_fn=_PREEXEC)  # fmt: skip
        sent = False
        try:
            while proc.poll() is None:
                time.sleep(0.5)
                if not sent:
                    signum = ray.get(flag.get.remote())
                    if signum:
                        proc.send_signal(signum)
                        sent = True
        except KeyboardInterrupt:  # a forced cancel
            proc.send_signal(signal.SIGINT)
            proc.wait()
    return proc.returncode, time.perf_counter() - start, node, cotransport_env.__version__


class _StopFlag:
    """The study's stop signal, for its Ray tasks to poll (0: none)."""

    def __init__(self):
        self.signum = 0

    def set(self, signum: int) -> None:
        self.signum = int(signum)

    def get(self) -> int:
        return self.signum


class RayBackend:
    """Every job a Ray task with one CPU, on a local Ray or a cluster (:mod:`training.cluster`
    joined it and checked its CPUs)."""

    name = "ray"

    def __init__(self, cpus: float):
        import ray

        self.ray = ray
        self.cpus = int(cpus)
        self.lanes = max(1, self.cpus)
        self.task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        self.flag = ray.remote(num_cpus=0)(_StopFlag).remote()
        self.cwd = os.getcwd()
        self.running: dict = {}  # ObjectRef -> (key, start)

    def capacity(self) -> int:
        return self.lanes - len(self.running)

    def submit(self, key: str, argv: list[str], log: Path) -> None:
        ref = self.task.remote(argv, str(Path(log).resolve()), job_env(), self.cwd, self.flag)
        self.running[ref] = (key, time.perf_counter())

    def _collect(self, refs) -> list[tuple[str, int, float, str]]:
        import cotransport_env

        done = []
        for ref in refs:
            key, start = self.running.pop(ref)
            try:
                code, wall, node, version = self.ray.get(ref)
            except (self.ray.exceptions.TaskCancelledError, self.ray.exceptions.RayError) as exc:
                done.append((key, -1, time.perf_counter() - start, f"ray ({type(exc).__name__})"))
                continue
            if version != cotransport_env.__version__:
                raise RuntimeError(
                    f"node {node} runs cotransport-env {version}, the driver "
                    f"{cotransport_env.__version__}: install the same package on every node"
                )
            done.append((key, code, wall, f"ray:{node}"))
        return done

    def poll(self, timeout: float) -> list[tuple[str, int, float, str]]:
        if not self.running:
            time.sleep(timeout)
            return []
        ready, _ = self.ray.wait(list(self.running), num_returns=len(self.running),
                                 timeout=timeout)  # fmt: skip
        return self._collect(ready)

    def stop(self, signum: int) -> list[tuple[str, int, float, str]]:
        """The signal to every running job (through the flag the tasks poll), then their ends."""
        self.ray.get(self.flag.set.remote(signum))
        refs = list(self.running)
        self.ray.wait(refs, num_returns=len(refs))
        return self._collect(refs)

    def close(self) -> None:
        for ref in list(self.running):
            self.ray.cancel(ref, force=True)
        self.running.clear()


# ---------------------------------------------------------------------------- progress
class Progress:
    """One status line: jobs done of the total, the running ones, elapsed time and an estimate
    of what remains from the wall times recorded by the last study (tqdm's bar where tqdm is
    installed, plain lines otherwise)."""

    def __init__(self, total: int, done: int):
        self.start = time.perf_counter()
        self.total = total
        self.bar = None
        try:
            from tqdm import tqdm

            if not sys.stderr.isatty():  # a log, not a terminal: a line per finished job
                raise ImportError
            self.bar = tqdm(total=total, initial=done, unit="job", dynamic_ncols=True,
                            file=sys.stderr, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} {postfix}")  # fmt: skip
        except ImportError:
            pass
        self.done = done

    def update(self, done: int, running: list[str], remaining_seconds: float,
               at_least: bool = False) -> None:  # fmt: skip
        elapsed = time.perf_counter() - self.start
        if not math.isfinite(remaining_seconds):
            eta = "?"
        else:  # ">=": jobs of a kind not timed yet count as nothing
            eta = f"{'>=' if at_least else '~'}{remaining_seconds / 60:.0f} min"
        text = f"elapsed {elapsed / 60:.1f} min, left {eta}; running: {', '.join(running) or '-'}"
        if self.bar is not None:
            self.bar.update(done - self.done)
            self.bar.set_postfix_str(text, refresh=True)
        elif done != self.done:
            print(f"[study] {done}/{self.total} jobs; {text}", flush=True)
        self.done = done

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(
    backend,
    ready: Callable[[], list],
    start: Callable[[object], tuple[list[str], Path]],
    finish: Callable[[str, int, float, str], None],
    progress: Callable[[], None],
    on_stop: Callable[[int], None],
    poll_seconds: float = 0.5,
) -> int | None:
    """Drive ``backend`` until ``ready()`` has nothing left and nothing runs: each ready job is
    started (``start(job)`` gives its command and log) while the backend has room; each
    finished one goes to ``finish``. A SIGINT or SIGTERM stops the jobs (``on_stop`` first, then
    the signal forwarded to them and their ends passed to ``finish``) and returns its number;
    ``None`` when everything ran."""
    with StopSignals(replace_any=True) as stops:
        # A hang-up (the terminal or ssh session closed) stops the study as SIGTERM does.
        hangup = signal.signal(signal.SIGHUP, lambda *_: stops.caught.append(signal.SIGTERM))
        try:
            while True:
                if stops.first() is not None:
                    on_stop(stops.first())
                    for result in backend.stop(stops.first()):
                        finish(*result)
                    return stops.first()
                for job in ready()[: max(0, backend.capacity())]:
                    argv, log = start(job)
                    backend.submit(job.key, argv, log)
                if not backend.running:
                    if not ready():
                        return None
                    continue
                for result in backend.poll(poll_seconds):
                    finish(*result)
                progress()
        finally:
            signal.signal(signal.SIGHUP, hangup)
            backend.close()
