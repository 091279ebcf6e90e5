"""A NaVIDA-style Qwen2.5-VL navigator on Hugging Face transformers (extra ``livevln[hf]``).

torch and transformers are imported only when a model is loaded; without them the error says
which extra to install. Frames: up to 8 evenly spaced history frames (first and last kept) and
the current one. The committed prefix is forced in training syntax right after the assistant
turn starts; decoding is greedy with a cap on new tokens; the answer is parsed by the grammar.
``infer_batch`` answers several requests (of several sessions) in one left-padded generate.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from livevln.adapters.extras import install_hint
from livevln.adapters.grammars import grammar
from livevln.adapters.navigators.prompt import PromptFields, PromptTemplate, load_template
from livevln.core.errors import ConfigError
from livevln.core.units import ActionUnit, expand
from livevln.core.validation import require_finite
from livevln.ports.navigator import NavReply, NavRequest

SPECIAL_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>",
                  "<|vision_end|>", "<|image_pad|>", "<|video_pad|>")

# The Qwen2.5-VL chat template, images first in the user turn.
CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for c in message['content'] %}{% if c['type'] == 'image' %}"
    "<|vision_start|><|image_pad|><|vision_end|>{% elif c['type'] == 'text' %}{{ c['text'] }}"
    "{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

def navida_prompt(instruction: str) -> str:
    """NaVIDA's prompt for ``instruction``: the chat navigator's default template, filled."""
    return _default_template().render(PromptFields(instruction))


@functools.cache
def _default_template() -> PromptTemplate:
    return load_template()


def _require() -> tuple[Any, Any]:
    try:
        import torch
        import transformers
    except ImportError as exc:
        raise ConfigError(
            "the Hugging Face navigator needs torch and transformers: "
            f"{install_hint('hf')} (torch==2.13.0 CPU builds work)") from exc
    return torch, transformers


def image_only_processor_class() -> Any:
    """Qwen2.5-VL's processor without the video processor it demands from transformers 4.52."""
    _, transformers = _require()

    base: Any = transformers.Qwen2_5_VLProcessor

    class ImageOnlyQwenVLProcessor(base):  # type: ignore[misc]
        attributes = ["image_processor", "tokenizer"]  # noqa: RUF012 (transformers' own name)

        def __init__(self, image_processor: Any = None, tokenizer: Any = None,
                     chat_template: str | None = None, **kwargs: Any) -> None:
            super().__init__(image_processor=image_processor, tokenizer=tokenizer,
                             video_processor=None, chat_template=chat_template, **kwargs)

    return ImageOnlyQwenVLProcessor


def evenly_spaced(frames: Sequence[Any], k: int) -> list[Any]:
    """At most ``k`` frames, evenly spaced, the first and the last always kept."""
    n = len(frames)
    if n <= k:
        return list(frames)
    if k == 1:
        return [frames[-1]]
    picks = sorted({round(i * (n - 1) / (k - 1)) for i in range(k)})
    return [frames[i] for i in picks]


@dataclass(frozen=True, slots=True)
class QwenVLConfig:
    model: str  # a folder written by save_pretrained (model, tokenizer and processor)
    grammar: str = "navida"
    history: int = 8
    max_new_tokens: int = 32
    min_new_tokens: int = 0
    constrain: bool = False  # only let the model emit tokens of the grammar's vocabulary
    image_size: int = 112  # frames are resized to this square before preprocessing

    def __post_init__(self) -> None:
        require_finite(self, "qwen")


class QwenVLNavigator:
    """The Navigator port on a Qwen2.5-VL checkpoint, with prefix forcing."""

    supports_prefix = True
    inputs = ("rgb",)

    def __init__(self, config: QwenVLConfig,
                 text_hook: Callable[[str, str], str] | None = None) -> None:
        torch, transformers = _require()
        path = Path(config.model)
        if not (path / "config.json").is_file():
            raise ConfigError(f"--model {config.model!r} is not a saved Qwen2.5-VL folder "
                              "(no config.json)")
        self.config = config
        self.grammar = grammar(config.grammar)
        self.torch = torch
        self.processor = image_only_processor_class().from_pretrained(str(path))
        self.tokenizer = self.processor.tokenizer
        self.model = transformers.Qwen2_5_VLForConditionalGeneration.from_pretrained(
            str(path)).eval()
        self.text_hook = text_hook  # tests: (prompt, generated) -> the text to parse instead
        self.history: list[Any] = []
        self._allowed: list[int] | None = None
        if config.constrain:
            self._allowed = self._grammar_tokens()

    def _grammar_tokens(self) -> list[int]:
        from livevln.core.units import STOP, Kind

        samples = [self.grammar.render((ActionUnit(k, s),)) for k in
                   (Kind.FORWARD, Kind.TURN_LEFT, Kind.TURN_RIGHT) for s in (1, 2, 3)]
        samples += [self.grammar.render((STOP,)), ", "]
        ids = {i for text in samples for i in self.tokenizer.encode(text)}
        ids.add(self.tokenizer.convert_tokens_to_ids("<|im_end|>"))
        return sorted(ids)

    def reset(self) -> None:
        self.history = []

    def _image(self, frame: Any) -> Any:
        from PIL import Image

        if isinstance(frame, dict):
            if frame.get("rgb") is not None:
                rgb = np.asarray(frame["rgb"], dtype=np.uint8)
            elif isinstance(frame.get("rgb_jpeg"), bytes):
                from livevln.adapters.transport.codec import jpeg_decode

                rgb = jpeg_decode(frame["rgb_jpeg"])
            else:
                raise ValueError("the frame has no RGB image")
        else:
            rgb = np.asarray(frame, dtype=np.uint8)
        size = self.config.image_size
        return Image.fromarray(rgb).convert("RGB").resize((size, size))

    def prompt(self, instruction: str, n_images: int, pending: Sequence[ActionUnit]) -> str:
        content: list[dict[str, str]] = [{"type": "image"} for _ in range(n_images)]
        content.append({"type": "text", "text": navida_prompt(instruction)})
        text = self.processor.apply_chat_template([{"role": "user", "content": content}],
                                                  add_generation_prompt=True, tokenize=False)
        return str(text) + self.forced_prefix(pending)

    def forced_prefix(self, pending: Sequence[ActionUnit]) -> str:
        """The committed units in training syntax, ended so that the model continues them
        ("forward 50 cm, turn left 30 degree,": the space belongs to the model's next token,
        as in training, so none is added)."""
        if not pending:
            return ""
        return self.grammar.render(tuple(pending), trailing=True)

    def infer(self, request: NavRequest) -> NavReply:
        (result,) = self.infer_batch([request])
        if isinstance(result, Exception):
            raise result
        return result

    def infer_batch(self, requests: Sequence[NavRequest],
                    histories: Sequence[list[Any]] | None = None) -> list[NavReply | Exception]:
        """Answer several requests in one generate: left padding and an attention mask over
        the prompts, each with its own frames and forced prefix, the grammar constraint on
        every row. Decoding is greedy: each answer is the one ``infer`` gives it alone up to
        padding's rounding (equal on the tiny model; a near-tie may flip in bf16 on a GPU).

        ``histories[i]`` is request i's frame history, read and appended to as ``infer``
        does ``self.history`` (the default for every request). A request that fails on its
        own (its frame) gets its exception in its place; when the batched generate fails,
        its requests are run one by one, so that only the failing one fails. Every reply's
        timing has ``batch``: the rows of its generate (0 for a frame that never got one)."""
        started = time.perf_counter()
        results: list[NavReply | Exception | None] = [None] * len(requests)
        rows: list[tuple[int, str, list[Any]]] = []
        for i, request in enumerate(requests):
            history = self.history if histories is None else histories[i]
            try:
                try:
                    current = self._image(request.observation.frame)
                except (ValueError, OSError) as exc:
                    results[i] = NavReply(request.round, (), False, f"bad frame: {exc}",
                                          {"batch": 0.0})
                    continue
                images = [*evenly_spaced(history, self.config.history), current]
                history.append(current)
                text = self.prompt(request.instruction, len(images), request.pending)
            except Exception as exc:  # this request's alone (a frame that is no JPEG)
                results[i] = exc
                continue
            rows.append((i, text, images))
        try:
            answered = self._generate(requests, rows, started)
        except Exception as exc:
            if len(rows) == 1:
                answered = [exc]
            else:  # one by one: only the request that fails again fails
                answered = []
                for row in rows:
                    try:
                        answered += self._generate(requests, [row], time.perf_counter())
                    except Exception as alone:
                        answered.append(alone)
        for (i, _, _), result in zip(rows, answered, strict=True):
            results[i] = result
        missing = [i for i, r in enumerate(results) if r is None]
        if missing:  # never: every request is a row or failed alone above
            raise RuntimeError(f"infer_batch left requests {missing} unanswered")
        return [r for r in results if r is not None]

    def _generate(self, requests: Sequence[NavRequest], rows: Sequence[tuple[int, str, list[Any]]],
                  started: float) -> list[NavReply | Exception]:
        """One generate over ``rows`` (request index, prompt, frames)."""
        if not rows:
            return []
        torch = self.torch
        inputs = self.processor(text=[text for _, text, _ in rows],
                                images=[image for _, _, images in rows for image in images],
                                padding=True, padding_side="left", return_tensors="pt")
        prepared = time.perf_counter()
        marks: list[float] = []

        def stamp(input_ids: Any, scores: Any) -> Any:
            marks.append(time.perf_counter())  # called once per generated token
            if self._allowed is not None:
                mask = torch.full_like(scores, float("-inf"))
                mask[:, self._allowed] = 0.0
                scores = scores + mask
            return scores

        end = self.tokenizer.convert_tokens_to_ids("<|im_end|>")
        with torch.no_grad():
            out = self.model.generate(
                **inputs, max_new_tokens=self.config.max_new_tokens,
                min_new_tokens=self.config.min_new_tokens, do_sample=False,
                logits_processor=[stamp],
                pad_token_id=self.tokenizer.pad_token_id, eos_token_id=end)
        done = time.perf_counter()
        n_in = inputs["input_ids"].shape[1]  # the padded prompt length, the same for every row
        first = marks[0] if marks else done
        replies: list[NavReply | Exception] = []
        for row, (i, text, _) in zip(out, rows, strict=True):
            tokens = row[n_in:].tolist()
            # A row that ended early is padded after its end token; alone it would stop there.
            new_tokens = tokens.index(end) + 1 if end in tokens else len(tokens)
            timing = {"preprocess_s": prepared - started, "prefill_s": first - prepared,
                      "decode_s": done - first, "new_tokens": float(new_tokens),
                      "batch": float(len(rows))}
            replies.append(self._answer(requests[i], text, tokens[:new_tokens], timing))
        return replies

    def _answer(self, request: NavRequest, prompt: str, tokens: list[int],
                timing: dict[str, float]) -> NavReply:
        generated = self.tokenizer.decode(tokens, skip_special_tokens=True)
        if self.text_hook is not None:
            generated = self.text_hook(prompt, generated)
        answer = self.forced_prefix(request.pending) + generated
        parsed = self.grammar.parse(answer)
        units = after_prefix(parsed.units, request.pending)
        if units is None or not units:
            why = "answer does not continue the forced prefix" if units is None else (
                "no readable action after the prefix")
            return NavReply(request.round, (), False, f"{why}: {generated[:80]!r}", timing)
        return NavReply(request.round, units, True, generated, timing)


def after_prefix(units: Sequence[ActionUnit], pending: Sequence[ActionUnit]
                 ) -> tuple[ActionUnit, ...] | None:
    """The units after the forced prefix, or None when the answer does not start with it."""
    want = expand(pending)
    got = expand(units)
    if got[: len(want)] != want:
        return None
    skipped = 0
    rest: list[ActionUnit] = []
    for unit in units:
        if skipped < len(want):
            skipped += max(1, unit.steps)
            continue
        rest.append(unit)
    return tuple(rest)


def save_tiny_model(path: Path, seed: int = 0, corpus: Sequence[str] = (),
                    train_steps: int = 0) -> Path:
    """Build and save a tiny random Qwen2.5-VL (about 200k parameters) with a byte-level BPE
    tokenizer trained on the spot: for smoke tests and demos, nothing downloaded.

    With ``train_steps`` > 0 it is then taught, for that many steps on random frames, to
    answer in the NaVIDA grammar (random but well-formed actions): enough to drive a robot
    end to end, not to navigate."""
    torch, transformers = _require()
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    texts = list(corpus) or [
        "forward 25 cm, turn left 30 degree, forward 75 cm, turn right 45 degree, stop",
        "forward 50 cm, turn right 15 degree, turn left 45 degree, forward 25 cm",
        navida_prompt("go"),
        "Leave the bedroom, turn left at the blue sofa and stop next to the table.",
    ] * 10
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.train_from_iterator(texts, trainers.BpeTrainer(
        vocab_size=500, special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    tokenizer = transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
        padding_side="left", chat_template=CHAT_TEMPLATE,
        additional_special_tokens=list(SPECIAL_TOKENS[1:]))
    ids = {s: tokenizer.convert_tokens_to_ids(s) for s in SPECIAL_TOKENS}
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )

    image_processor = Qwen2VLImageProcessorPil(patch_size=14, merge_size=2,
                                               temporal_patch_size=2, min_pixels=56 * 56,
                                               max_pixels=112 * 112)
    processor = image_only_processor_class()(image_processor=image_processor,
                                             tokenizer=tokenizer, chat_template=CHAT_TEMPLATE)
    special = {"bos_token_id": ids["<|endoftext|>"], "eos_token_id": ids["<|im_end|>"],
               "pad_token_id": ids["<|endoftext|>"]}
    config = transformers.Qwen2_5_VLConfig(
        text_config={"vocab_size": len(tokenizer), "hidden_size": 64, "intermediate_size": 128,
                     "num_hidden_layers": 2, "num_attention_heads": 4,
                     "num_key_value_heads": 2, "max_position_embeddings": 4096,
                     # mrope_section must sum to head_dim / 2 = 64 / 4 / 2
                     "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0,
                                         "mrope_section": [2, 3, 3]},
                     "rope_scaling": {"type": "mrope", "mrope_section": [2, 3, 3]},
                     **special},
        # out_hidden_size must equal the text hidden size; patch, merge and temporal sizes
        # must agree with the image processor's.
        vision_config={"depth": 2, "hidden_size": 32, "num_heads": 2, "intermediate_size": 64,
                       "out_hidden_size": 64, "patch_size": 14, "spatial_merge_size": 2,
                       "temporal_patch_size": 2, "window_size": 56, "fullatt_block_indexes": [1]},
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"], **special)
    torch.manual_seed(seed)
    model = transformers.Qwen2_5_VLForConditionalGeneration(config)
    if train_steps > 0:
        _teach_grammar(model, processor, tokenizer, train_steps, seed)
    model.eval()
    path.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(path))
    processor.save_pretrained(str(path))
    return path


def _teach_grammar(model: Any, processor: Any, tokenizer: Any, steps: int, seed: int) -> None:
    import random

    from PIL import Image

    torch, _ = _require()
    from livevln.core.units import STOP, Kind

    rng = random.Random(seed)
    g = grammar("navida")
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3)
    model.train()
    end = tokenizer.convert_tokens_to_ids("<|im_end|>")
    for _ in range(steps):
        units = [ActionUnit(rng.choice((Kind.FORWARD, Kind.FORWARD, Kind.TURN_LEFT,
                                        Kind.TURN_RIGHT)), rng.randint(1, 3))
                 for _ in range(3 if rng.random() < 0.8 else rng.randint(1, 2))]
        if rng.random() < 0.15:
            units[-1] = STOP
        answer = g.render(tuple(units))
        image = Image.fromarray(np.uint8(rng.random() * 255) * np.ones((112, 112, 3), np.uint8))
        content = [{"type": "image"}, {"type": "text", "text": navida_prompt("go")}]
        prompt = processor.apply_chat_template([{"role": "user", "content": content}],
                                               add_generation_prompt=True, tokenize=False)
        inputs = processor(text=[prompt + answer], images=[image], return_tensors="pt")
        n_prompt = processor(text=[prompt], images=[image], return_tensors="pt")[
            "input_ids"].shape[1]
        ids = inputs["input_ids"]
        ids = torch.cat([ids, torch.tensor([[end]])], dim=1)
        inputs["input_ids"] = ids
        inputs["attention_mask"] = torch.ones_like(ids)
        if "mm_token_type_ids" in inputs:
            inputs["mm_token_type_ids"] = torch.cat(
                [inputs["mm_token_type_ids"], torch.zeros((1, 1), dtype=torch.long)], dim=1)
        labels = ids.clone()
        labels[:, :n_prompt] = -100
        loss = model(**inputs, labels=labels).loss
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
