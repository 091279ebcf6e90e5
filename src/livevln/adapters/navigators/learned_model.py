"""The learned navigator's network (PyTorch): frames, instruction and forced prefix in, units out.

Imported only when a learned navigator is built or trained (``learned.load_policy``), so that
nothing else pays for torch. NaVIDA-like in its interface: the current frame plus a short history
(RGB-D through one small shared CNN), the instruction through a GRU over the templated
vocabulary, the frame's ``bumped`` flag (the last forward step hit something), and an
autoregressive unit decoder whose first inputs are the committed prefix
(forced decoding: the prefix is fed, never predicted), then ``horizon`` units decoded greedily.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from livevln.adapters.navigators.learned import BOS, FIRST_UNIT, N_TOKENS, PAD, STOP_TOKEN


@dataclass(frozen=True, slots=True)
class PolicyConfig:
    """The network's sizes; saved with the weights so a checkpoint rebuilds its own network."""

    width: int = 64  # model input, after pooling the stored frames
    height: int = 48
    history: int = 3  # frames before the current one
    frame_dim: int = 128
    text_dim: int = 128
    hidden: int = 256
    vocab: int = 64  # instruction words (the checkpoint's vocabulary sets it)
    max_prefix: int = 3
    horizon: int = 3

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


class FrameEncoder(nn.Module):  # type: ignore[misc]
    """RGB-D (4 channels, 0..1) at ``height`` x ``width`` to a vector; spatial layout kept (no
    global pooling): which side the free space is on is the whole point."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(4, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.ReLU(),
        )
        with torch.no_grad():
            n = self.conv(torch.zeros(1, 4, config.height, config.width)).numel()
        self.out = nn.Sequential(nn.Flatten(), nn.Linear(n, config.frame_dim), nn.ReLU())

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.out(self.conv(frames))


class NavPolicy(nn.Module):  # type: ignore[misc]
    """``forward(frames, words, bumped, tokens)``: logits over the unit tokens at every position
    of ``tokens`` (BOS, the prefix, then the target units: teacher forcing)."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.frames = FrameEncoder(config)
        self.words = nn.Embedding(config.vocab, 64, padding_idx=0)
        self.text = nn.GRU(64, config.text_dim, batch_first=True)
        n_frames = config.history + 1
        self.context = nn.Sequential(
            nn.Linear(n_frames * config.frame_dim + config.text_dim + 1, config.hidden),
            nn.ReLU())
        self.units = nn.Embedding(N_TOKENS, 32, padding_idx=PAD)
        self.decoder = nn.GRU(32 + config.hidden, config.hidden, batch_first=True)
        self.head = nn.Linear(config.hidden, N_TOKENS)

    def encode(self, frames: torch.Tensor, words: torch.Tensor, bumped: torch.Tensor
               ) -> torch.Tensor:
        """frames [B, T, 4, H, W] (current last), words [B, L], bumped [B] (0 or 1) ->
        context [B, hidden]."""
        b, t = frames.shape[:2]
        seen = self.frames(frames.reshape(b * t, *frames.shape[2:])).reshape(b, -1)
        lengths = (words != 0).sum(dim=1).clamp(min=1).cpu()
        packed = nn.utils.rnn.pack_padded_sequence(self.words(words), lengths, batch_first=True,
                                                   enforce_sorted=False)
        _, text = self.text(packed)
        flag = bumped.to(seen.dtype).reshape(b, 1)
        return self.context(torch.cat([seen, text[0], flag], dim=1))

    def decode(self, context: torch.Tensor, tokens: torch.Tensor,
               state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits for each position of ``tokens`` [B, S], and the decoder's state after them."""
        steps = tokens.shape[1]
        inputs = torch.cat([self.units(tokens),
                            context.unsqueeze(1).expand(-1, steps, -1)], dim=2)
        h0 = context.unsqueeze(0).contiguous() if state is None else state
        out, state = self.decoder(inputs, h0)
        return self.head(out), state

    def forward(self, frames: torch.Tensor, words: torch.Tensor, bumped: torch.Tensor,
                tokens: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(frames, words, bumped), tokens)[0]

    def generate(self, frames: torch.Tensor, words: torch.Tensor, bumped: torch.Tensor,
                 prefix: list[list[int]], horizon: int | None = None) -> list[list[int]]:
        """Greedy continuation of each row's forced ``prefix`` (unit tokens, maybe empty):
        ``horizon`` unit tokens per row, cut after STOP."""
        with torch.no_grad():
            return self._generate(frames, words, bumped, prefix,
                                  horizon or self.config.horizon)

    def _generate(self, frames: torch.Tensor, words: torch.Tensor, bumped: torch.Tensor,
                  prefix: list[list[int]], horizon: int) -> list[list[int]]:
        context = self.encode(frames, words, bumped)
        answers: list[list[int]] = []
        for row, forced in enumerate(prefix):
            ctx = context[row:row + 1]
            logits, state = self.decode(ctx, torch.tensor([[BOS, *forced]]))
            answer: list[int] = []
            for _ in range(horizon):
                logits[..., :FIRST_UNIT] = -1e9  # only unit tokens are answers
                token = int(logits[0, -1].argmax())
                answer.append(token)
                if token == STOP_TOKEN:
                    break
                logits, state = self.decode(ctx, torch.tensor([[token]]), state)
            answers.append(answer)
        return answers


def build(config: PolicyConfig) -> NavPolicy:
    return NavPolicy(config)


def save(model: NavPolicy, path: Any, vocab: list[str], meta: dict[str, Any]) -> None:
    torch.save({"config": model.config.to_dict(), "state_dict": model.state_dict(),
                "vocab": vocab, "meta": meta}, path)


def load(path: Any) -> tuple[NavPolicy, list[str], dict[str, Any]]:
    """A checkpoint written by ``save``: plain tensors and Python values only (weights_only)."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    model = NavPolicy(PolicyConfig(**blob["config"]))
    model.load_state_dict(blob["state_dict"])
    model.eval()
    return model, list(blob["vocab"]), dict(blob.get("meta", {}))
