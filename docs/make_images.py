"""Regenerate the README's pictures in docs/img/ from the command line tools (about 2 min).

    python docs/make_images.py [--work DIR]

1. ``rvdjax simulate`` (the paper scenario, noise on): Figs. 2-5 side by side,
   ``docs/img/paper_figs2-5.png``, and the 3-D approach, ``docs/img/approach_3d.png``;
   ``rvdjax simulate --preset realistic``: its approach in the corridor and its actuators,
   ``docs/img/realistic_approach.png`` and ``docs/img/realistic_flight.png``;
2. ``rvdjax montecarlo --n 64`` (the paper's dispersions, 20 s): the envelope,
   ``docs/img/montecarlo_envelope.png``, and the bundle of approach paths,
   ``docs/img/montecarlo_approach.png``;
3. ``rvdjax tune --quick`` with 12 Adam steps on the full 20 s horizon: the learning curve,
   ``docs/img/tune_learning_curve.png``.

Each picture is written as an 8-bit palette PNG (< 300 KB). The runs' own outputs (summary,
metrics) stay in ``--work`` (default: a temporary directory).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image

IMG = Path(__file__).resolve().parent / "img"

SIMULATE = ["simulate"]
MONTECARLO = ["montecarlo", "--n", "64", "--chunk-size", "64", "--quiet"]
TUNE = [
    "tune",
    "--quick",
    "--steps",
    "12",
    "--set",
    "tune.horizon=0",
    "--set",
    "tune.validate_every=3",
    "--quiet",
]


def _rvdjax(args: list[str], out: Path) -> None:
    cmd = [sys.executable, "-c", "from rvdjax.cli import main; raise SystemExit(main())"]
    print("rvdjax", " ".join(args), "--out", out, flush=True)
    subprocess.run([*cmd, *args, "--out", str(out)], check=True)


def _save(im: Image.Image, name: str, width: int) -> Path:
    im = im.convert("RGB")
    if im.width > width:
        im = im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)
    path = IMG / name
    im.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB)")
    return path


def paper_figures(run: Path) -> Path:
    names = ["fig2_position.png", "fig3_attitude.png", "fig4_force.png", "fig5_torque.png"]
    figs = [Image.open(run / n).convert("RGB") for n in names]
    w, h = figs[0].size
    grid = Image.new("RGB", (2 * w, 2 * h), "white")
    for i, f in enumerate(figs):
        grid.paste(f.resize((w, h)), ((i % 2) * w, (i // 2) * h))
    return _save(grid, "paper_figs2-5.png", 1400)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", metavar="DIR", help="where the runs write (default: a temp dir)")
    args = p.parse_args(argv)
    IMG.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work or tmp)
        _rvdjax(SIMULATE, work / "paper")
        paper_figures(work / "paper")
        _save(Image.open(work / "paper" / "approach_3d.png"), "approach_3d.png", 700)
        _rvdjax(["simulate", "--preset", "realistic"], work / "realistic")
        _save(Image.open(work / "realistic" / "approach_3d.png"), "realistic_approach.png", 700)
        _save(Image.open(work / "realistic" / "flight.png"), "realistic_flight.png", 900)
        _rvdjax(MONTECARLO, work / "montecarlo")
        _save(Image.open(work / "montecarlo" / "envelope.png"), "montecarlo_envelope.png", 825)
        mc_approach = Image.open(work / "montecarlo" / "approach_3d.png")
        _save(mc_approach, "montecarlo_approach.png", 700)
        _rvdjax(TUNE, work / "tune")
        _save(Image.open(work / "tune" / "learning_curve.png"), "tune_learning_curve.png", 768)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
