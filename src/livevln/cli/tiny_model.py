"""``livevln tiny-model``: a tiny random Qwen2.5-VL checkpoint for smoke tests."""

from __future__ import annotations

import argparse
from pathlib import Path

from livevln.cli.options import _index


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``tiny-model``'s options."""
    tiny = sub.add_parser(
        "tiny-model",
        help="build a tiny random Qwen2.5-VL checkpoint for smoke tests (needs the [hf] extra)",
        description=(
            "Build and save a ~200k-parameter Qwen2.5-VL with a tokenizer trained on the spot "
            "(nothing is downloaded). --train-steps teaches it to answer in the NaVIDA "
            "grammar (well-formed, random actions) so that it can drive a robot end to end."
        ),
    )
    tiny.add_argument("--out", type=Path, required=True, help="folder to write the model to")
    tiny.add_argument("--train-steps", type=_index, default=0,
                      help="teaching steps on the NaVIDA grammar (default: 0, random weights)")
    tiny.add_argument("--seed", type=int, default=0, help="weights seed (default: 0)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    from livevln.adapters.navigators.hf_qwen import save_tiny_model

    path = save_tiny_model(args.out, seed=args.seed, train_steps=args.train_steps)
    print(f"tiny Qwen2.5-VL written to {path}; serve it with: livevln serve "
          f"--navigator hf-qwen-vl --model {path}")
    return 0
