"""Pictures of the paper's robot: ``ttrs animate`` along the helix and ``ttrs workspace``.

Runs the two commands (as a user would) and keeps a still of the animation (the frame at
t = 2 s) and the workspace figure; ``--gif`` also keeps the animation.

Run:  python examples/plot_robot_pictures.py  [--out docs] [--gif motion.gif]
Writes docs/figures/robot_helix_still.png and docs/figures/workspace.png.
"""

import argparse
import shutil
import tempfile
from pathlib import Path

from PIL import Image

from ttrs_jax.cli import main as ttrs


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs"))
    parser.add_argument("--gif", help="also keep the animation here")
    args = parser.parse_args()
    figures = Path(args.out) / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        gif = Path(tmp) / "robot_helix.gif"
        # 10 frames/s at 1x: frame 20 is t = 2 s.
        assert ttrs(["animate", "helix", "--out", str(gif), "--fps", "10", "--size", "800x400"]) == 0
        with Image.open(gif) as image:
            image.seek(20)
            image.convert("RGB").save(figures / "robot_helix_still.png")
        if args.gif:
            shutil.copyfile(gif, args.gif)
    assert ttrs(["workspace", "--out", str(figures / "workspace.png")]) == 0


if __name__ == "__main__":
    main()
