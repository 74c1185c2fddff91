"""Open a run's recording in the rerun viewer, or render a screenshot of it without a display.

    python scripts/view_run.py OUT/recording.rrd
    python scripts/view_run.py OUT --screenshot docs/run.png --size 1280x720

The screenshot comes from rerun's native viewer running headless on software Vulkan (Mesa's
lavapipe: Debian package ``mesa-vulkan-drivers``), driven until the data has loaded. Opening a
window needs a display; without one, use ``--screenshot`` or ``rerun --serve-web OUT/recording.rrd``
and open the URL it prints.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

from world_model.cli import ArgumentParser, RunError, UsageError, positive_int
from world_model.recording import check_recording, render_screenshot, software_vulkan, viewer_binary


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", type=Path, help="a .rrd file, or a run folder holding recording.rrd")
    p.add_argument("--screenshot", type=Path, default=None, metavar="PNG",
                   help="render the viewer headless into this PNG instead of opening a window")
    p.add_argument("--size", default="1280x720", help="window size for --screenshot, WIDTHxHEIGHT (default 1280x720)")
    p.add_argument("--timeout", type=positive_int, default=180, help="seconds to wait for a screenshot (default 180)")
    args = p.parse_args(argv)
    if not re.fullmatch(r"[1-9]\d{1,4}x[1-9]\d{1,4}", args.size):
        raise UsageError(f"--size must be WIDTHxHEIGHT like 1280x720, got {args.size!r}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    recording, footer = check_recording(args.recording)
    if not footer:
        print(f"note: {recording} has no footer (the run was killed?); the viewer reads it anyway, and "
              f"`rerun rrd optimize {recording} -o FIXED.rrd` rewrites it whole", file=sys.stderr)  # fmt: skip
    if args.screenshot is not None:
        if not software_vulkan():
            raise RunError("a headless screenshot needs a Vulkan driver: apt-get install mesa-vulkan-drivers")
        print(render_screenshot(recording, args.screenshot, args.size, args.timeout))
        return 0
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and sys.platform.startswith("linux"):
        raise RunError(f"no display to open a window on; use --screenshot PNG, or `rerun --serve-web {recording}`")
    return subprocess.run([viewer_binary(), str(recording)]).returncode

