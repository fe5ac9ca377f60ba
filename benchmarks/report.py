"""Where a benchmark's table goes: printed, and written to ``benchmarks/results/<name>.md``.

Every script of ``benchmarks/`` ends with :func:`publish`, so the speed page of the site
includes the file the last run wrote (never a hand copy of a printed table). Each file says
the command that made it and the machine it ran on (CPU, cores, Python and the libraries that
set the speed, the date).
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import os
import platform
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
LIBRARIES = ("numpy", "numba", "torch", "gymnasium")


def default_out(name: str) -> Path:
    """``benchmarks/results/<name>.md`` of this checkout (whatever the working directory)."""
    return RESULTS / f"{name}.md"


def add_out_argument(parser: argparse.ArgumentParser, name: str) -> None:
    """The ``--out`` option every benchmark takes, defaulting to :func:`default_out`."""
    parser.add_argument(
        "--out",
        type=Path,
        default=default_out(name),
        help=f"the table's file (default: benchmarks/results/{name}.md)",
    )


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> str:
    """One line naming the machine and the versions that set the speed."""
    versions = []
    for lib in LIBRARIES:
        try:
            versions.append(f"{lib} {importlib.metadata.version(lib)}")
        except importlib.metadata.PackageNotFoundError:
            continue
    return (
        f"{_cpu_model()}, {os.cpu_count()} logical CPUs, {platform.system()}, "
        f"Python {platform.python_version()}, " + ", ".join(versions)
    )


def command(name: str, argv: list[str] | None) -> str:
    """The command line that reproduces this run (``argv`` None: the process's own)."""
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join(["python -m benchmarks." + name, *args])


def publish(name: str, body: str, out: Path, argv: list[str] | None = None) -> str:
    """Print ``body`` (markdown) and write it to ``out`` with the command and the machine.

    Returns the text written.
    """
    if not isinstance(out, Path):
        raise TypeError(f"out must be a pathlib.Path, got {type(out).__name__}")
    cmd = command(name, argv)
    today = datetime.date.today().isoformat()
    text = f"<!-- {cmd} -->\n{body.strip()}\n\n*`{cmd}` on {today}: {machine()}.*\n"
    print(text)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return text
