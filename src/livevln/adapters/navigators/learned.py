"""The learned navigator: a small NaVIDA-like network trained in the embedded world, behind the
Navigator port (torch is imported only when a checkpoint is loaded).

What it reads: ``frame["rgb"]`` (H, W, 3 uint8), ``frame["depth"]`` (H, W metres) and
``frame["bumped"]`` (the last forward step hit something; False when absent), the instruction and
the committed ``pending`` prefix, forced into its decoder. What it answers: the
next units in NaVIDA's grammar (``forward 50 cm, turn left 30 degree``), parsed back by the
grammar as any text model's answer is. The token layout, the instruction's words and the frame
planes live here, without torch, because the trainer (``livevln.learn``) writes its data with them.
"""

from __future__ import annotations

import pickle
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from livevln.adapters.extras import missing_extra
from livevln.adapters.grammars import grammar
from livevln.core.errors import ConfigError
from livevln.core.units import MAX_STEPS, STOP, ActionUnit, Kind
from livevln.ports.navigator import NavReply, NavRequest

# ---- unit tokens: PAD, BOS, then forward / left / right x 1..3 steps, then STOP ------------------

PAD, BOS, FIRST_UNIT = 0, 1, 2
_KINDS = (Kind.FORWARD, Kind.TURN_LEFT, Kind.TURN_RIGHT)
UNITS: tuple[ActionUnit, ...] = (
    *(ActionUnit(k, s) for k in _KINDS for s in range(1, MAX_STEPS + 1)), STOP)
STOP_TOKEN = FIRST_UNIT + len(UNITS) - 1
N_TOKENS = FIRST_UNIT + len(UNITS)
_TOKEN_OF = {u: FIRST_UNIT + i for i, u in enumerate(UNITS)}


def unit_token(unit: ActionUnit) -> int:
    return _TOKEN_OF[unit]


def token_unit(token: int) -> ActionUnit:
    return UNITS[token - FIRST_UNIT]


# ---- the instruction's words ---------------------------------------------------------------------


def words_of(text: str) -> list[str]:
    """The templated instruction's words, as the VLN-CE tokens split them."""
    return text.lower().replace(",", " ,").replace(".", " .").split()


def word_ids(text: str, vocab: Sequence[str], length: int = 48) -> npt.NDArray[np.int64]:
    """Word ids (0 pad, 1 unknown), cut or padded to ``length``."""
    index = {w: i for i, w in enumerate(vocab)}
    ids = [index.get(w, 1) for w in words_of(text)][:length]
    return np.array(ids + [0] * (length - len(ids)), dtype=np.int64)


# ---- frames --------------------------------------------------------------------------------------

FRAME_W, FRAME_H = 128, 96
"""The size the training data is rendered at, and so the frames a run should send it."""
DEPTH_RANGE_M = 10.0


def quantize_depth(depth: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    """Metric depth as uint8 (4 cm steps up to 10 m): what the data set stores."""
    scaled = np.clip(np.asarray(depth, dtype=np.float32) / DEPTH_RANGE_M, 0.0, 1.0)
    quantized: npt.NDArray[np.uint8] = np.round(scaled * 255).astype(np.uint8)
    return quantized


def planes(rgb: npt.NDArray[np.uint8], depth_q: npt.NDArray[np.uint8], width: int, height: int
           ) -> npt.NDArray[np.float32]:
    """RGB and quantized depth as 4 float planes in 0..1 at ``height`` x ``width`` (block means
    when the frame is a whole multiple of that size, else nearest pixels)."""
    stack = np.concatenate([rgb, depth_q[..., None]], axis=2).astype(np.float32) / 255.0
    h, w = stack.shape[:2]
    if h % height == 0 and w % width == 0:
        fy, fx = h // height, w // width
        stack = stack.reshape(height, fy, width, fx, 4).mean(axis=(1, 3))
    else:
        ys = (np.arange(height) * h // height)
        xs = (np.arange(width) * w // width)
        stack = stack[ys][:, xs]
    return np.ascontiguousarray(stack.transpose(2, 0, 1))


# ---- the navigator -------------------------------------------------------------------------------


def load_policy(path: str | Path) -> tuple[Any, list[str], dict[str, Any]]:
    """The network, its vocabulary and its card from a checkpoint (needs torch)."""
    try:
        import torch  # noqa: F401
    except ImportError as exc:
        raise missing_extra("torch", "the learned navigator") from exc
    from livevln.adapters.navigators import learned_model

    try:
        return learned_model.load(path)
    except (OSError, EOFError, pickle.UnpicklingError, RuntimeError, KeyError, TypeError,
            ValueError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:120]
        raise ConfigError(f"{path}: not a learned navigator checkpoint ({first})") from exc


class LearnedNavigator:
    """Answers from the frames it was sent (the current one and the last ``history``), the
    instruction and the forced prefix; ``prefix=False`` runs it in skip mode (no prefix: the
    runtime drops the steps that ran since the frame)."""

    def __init__(self, model: Any, vocab: list[str], *, prefix: bool = True) -> None:
        self.model = model
        self.vocab = vocab
        self.config = model.config
        self.supports_prefix = prefix
        self.grammar = grammar("navida")
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, prefix: bool = True) -> LearnedNavigator:
        model, vocab, _ = load_policy(path)
        return cls(model, vocab, prefix=prefix)

    def reset(self) -> None:
        self._history: deque[npt.NDArray[np.float32]] = deque(maxlen=self.config.history + 1)
        self._instruction = ""
        self._words = word_ids("", self.vocab)

    def observe(self, frame: Any) -> npt.NDArray[np.float32]:
        """The model's input stack [T, 4, H, W] after adding ``frame`` (the oldest repeated
        while the history is short, as in training)."""
        rgb = np.asarray(frame["rgb"], dtype=np.uint8)
        depth_q = quantize_depth(frame["depth"])
        self._history.append(planes(rgb, depth_q, self.config.width, self.config.height))
        frames = list(self._history)
        frames = [frames[0]] * (self.config.history + 1 - len(frames)) + frames
        return np.stack(frames)

    def infer(self, request: NavRequest) -> NavReply:
        import torch

        frame = request.observation.frame
        if not isinstance(frame, dict) or "rgb" not in frame or frame.get("depth") is None:
            return NavReply(request.round, (), readable=False,
                            text="the learned navigator needs frame['rgb'] and frame['depth']")
        if request.instruction != self._instruction:
            self._instruction = request.instruction
            self._words = word_ids(request.instruction, self.vocab)
        stack = self.observe(frame)
        pending = request.pending if self.supports_prefix else ()
        forced = [unit_token(u) for u in pending if u in _TOKEN_OF][-self.config.max_prefix:]
        bumped = torch.tensor([1.0 if frame.get("bumped") else 0.0])
        torch.set_num_threads(1)
        answer = self.model.generate(torch.from_numpy(stack[None]),
                                     torch.from_numpy(self._words[None]), bumped, [forced])[0]
        text = self.grammar.render(tuple(token_unit(t) for t in answer))
        parsed = self.grammar.parse(text)
        if not parsed.readable:
            return NavReply(request.round, (), readable=False, text=text)
        return NavReply(request.round, parsed.units, text=text)
