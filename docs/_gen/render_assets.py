"""Renders the site's animated rollouts into ``docs/assets/`` with ``training.render``.

    python docs/_gen/render_assets.py [--only NAME ...]     # or: make docs-assets

Run once and commit the GIFs: the site embeds them and ``make docs`` never renders. Each GIF
is ``training.render``'s output, downscaled and palette-reduced with Pillow so that it stays
a few hundred KB.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ASSETS = ROOT / "docs" / "assets"
SIZE = 224  # pixels across (training.render draws 600)
FPS = "5"  # training.render keeps every 4th frame of the 20 Hz episode

#: name -> training.render arguments (every one a short episode at a low frame rate).
ROLLOUTS: dict[str, list[str]] = {
    # CoTransport-v1: the paper's controller from the paper's start (Section V)
    "single": ["--policy", "qp", "--command", "paper", "--start", "paper", "--steps", "240"],
    # the vector env's copies are single envs seeded s + k: copy 3 of a batch seeded 0
    "vector": ["--policy", "qp", "--seed", "3", "--command", "lissajous", "--steps", "200"],
    # cotransport_v1: a shipped MAPPO run (one actor shared by the three robots)
    "pettingzoo": ["--policy", "training/models/nominal/mappo/seed0", "--steps", "200"],
    # the TorchRL env batches any N and dim: 4 robots in 3D
    "torchrl": ["--policy", "qp", "--n-robots", "4", "--dim", "3", "--steps", "200"],
    # the BenchMARL task's shipped MAPPO run
    "benchmarl": ["--policy", "training/models/nominal/benchmarl_mappo/seed0", "--steps", "200"],
    # a scenario: one robot fails mid-episode (the tuned QP's gains need not be given here)
    "failure": [
        "--policy", "qp", "--scenario", "failure", "--episode-seconds", "12", "--seed", "1",
    ],
}  # fmt: skip


def shrink(src: Path, dst: Path) -> None:
    from PIL import Image, ImageSequence

    with Image.open(src) as im:
        duration = im.info.get("duration", 100)
        frames = [
            f.convert("RGB")
            .resize((SIZE, SIZE), Image.LANCZOS)
            .quantize(colors=32, dither=Image.Dither.NONE)
            for f in ImageSequence.Iterator(im)
        ]
    frames[0].save(
        dst, save_all=True, append_images=frames[1:], duration=duration, loop=0, optimize=True
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=sorted(ROLLOUTS), default=sorted(ROLLOUTS))
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from training import render

    ASSETS.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only:
            raw = Path(tmp) / f"{name}.gif"
            render.main([*ROLLOUTS[name], "--fps", FPS, "--out", str(raw)])
            out = ASSETS / f"rollout_{name}.gif"
            shrink(raw, out)
            print(f"{out.relative_to(ROOT)}: {out.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main()
