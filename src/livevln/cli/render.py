"""``livevln render``: what the robot sees at an episode's start, as RGB and depth PNGs."""

from __future__ import annotations

import argparse
import io
from pathlib import Path

from livevln.cli.options import MAX_PIXELS, _index, _pixels
from livevln.core.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``render``'s options."""
    render = sub.add_parser(
        "render",
        help="save what the robot sees at an episode's start: RGB and depth PNGs",
        description="Render the start view of one episode (RGB, and depth scaled 0-5 m).",
    )
    render.add_argument("--split", default="val_unseen", help="split (default: val_unseen)")
    render.add_argument("--episode", type=_index, default=0, help="episode index (default: 0)")
    render.add_argument("--width", type=_pixels, default=640,
                        help=f"pixels, 1..{MAX_PIXELS} (default: 640)")
    render.add_argument("--height", type=_pixels, default=480,
                        help=f"pixels, 1..{MAX_PIXELS} (default: 480)")
    render.add_argument("--out", type=Path, default=Path("runs/frames"),
                        help="output folder (default: runs/frames)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    return render(args.split, args.episode, args.width, args.height, args.out)


def render(split: str, index: int, width: int, height: int, out: Path) -> int:
    import numpy as np
    from PIL import Image

    from livevln.world.episodes import check_start, load_episodes
    from livevln.world.sim import World

    episodes = load_episodes(split)
    if not 0 <= index < len(episodes):
        raise ConfigError(f"--episode must be in 0..{len(episodes) - 1} (the episodes of "
                          f"{split}), got {index}")
    episode = episodes[index]
    world = World.from_seed(episode.scene_seed, width=width, height=height)
    import mujoco  # only now: importing livevln.world chose its OpenGL platform first

    try:
        check_start(episode, world)
        rgb, depth = world.render(episode.start)
    except mujoco.FatalError as exc:  # the GL back end refused the framebuffer
        raise ConfigError(f"--width {width} --height {height}: cannot render at this size "
                          f"here ({exc})") from None
    finally:
        world.close()
    from livevln.files.atomic import run_folder, write_bytes

    run_folder(out, "--out")
    assert depth is not None
    scaled = np.clip(depth / 5.0, 0.0, 1.0)
    near_bright = (255 * (1.0 - scaled)).astype(np.uint8)
    for name, pixels in (("rgb.png", rgb), ("depth.png", near_bright)):
        png = io.BytesIO()
        Image.fromarray(pixels).save(png, format="PNG")
        write_bytes(out / name, png.getvalue())
    raw = io.BytesIO()
    np.save(raw, depth)
    write_bytes(out / "depth_m.npy", raw.getvalue())
    print(f"{episode.episode_id}: {episode.instruction}")
    print(f"wrote {out}/rgb.png, {out}/depth.png (near = bright, 5 m = black), depth_m.npy")
    return 0
