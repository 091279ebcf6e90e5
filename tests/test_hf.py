"""The Hugging Face Qwen2.5-VL navigator, end to end on the CPU with a tiny random model."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from livevln.adapters.navigators.hf_qwen import after_prefix, evenly_spaced
from livevln.core.errors import ConfigError
from livevln.core.units import FORWARD, STOP, ActionUnit, Kind
from livevln.ports.navigator import NavRequest, Observation


def test_evenly_spaced_keeps_the_ends() -> None:
    assert evenly_spaced(list(range(20)), 8) == [0, 3, 5, 8, 11, 14, 16, 19]
    assert evenly_spaced([1, 2, 3], 8) == [1, 2, 3]
    assert evenly_spaced(list(range(5)), 1) == [4]


def test_after_prefix_drops_exactly_the_forced_units() -> None:
    two = ActionUnit(Kind.FORWARD, 2)
    left = ActionUnit(Kind.TURN_LEFT, 2)
    assert after_prefix((two, left, STOP), (two,)) == (left, STOP)
    assert after_prefix((left,), (two,)) is None  # the answer ignored the prefix
    assert after_prefix((two,), ()) == (two,)


def test_a_clear_error_without_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    from livevln.adapters.navigators import hf_qwen

    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(ConfigError, match=r"pip install '\.\[hf\]' in a livevln checkout"):
        hf_qwen.QwenVLNavigator(hf_qwen.QwenVLConfig(model="/nowhere"))


torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from livevln.adapters.navigators.hf_qwen import (  # noqa: E402
    QwenVLConfig,
    QwenVLNavigator,
    save_tiny_model,
)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_model(tmp_path_factory.mktemp("tiny") / "qwen")


def frame(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"rgb": (rng.random((48, 64, 3)) * 255).astype(np.uint8)}


def request(i: int, pending: tuple[ActionUnit, ...] = ()) -> NavRequest:
    return NavRequest(i, Observation(i, 0.0, frame(i)), pending=pending,
                      instruction="Leave the bedroom and stop next to the blue sofa.")


def test_prompt_frames_and_forcing(model_dir: Path) -> None:
    seen: list[str] = []
    nav = QwenVLNavigator(QwenVLConfig(str(model_dir), max_new_tokens=4, min_new_tokens=4),
                          text_hook=lambda prompt, text: seen.append(prompt) or text)
    for i in range(12):
        nav.infer(request(i))
    prompt = seen[-1]
    assert prompt.count("<|vision_start|>") == 9  # 8 evenly spaced history frames + current
    assert "blue sofa" in prompt and prompt.startswith("<|im_start|>user\n")
    nav.infer(request(12, (ActionUnit(Kind.FORWARD, 2), ActionUnit(Kind.TURN_LEFT))))
    assert seen[-1].endswith("<|im_start|>assistant\nforward 50 cm, turn left 15 degree,")
    images = [nav._image(frame(0))] * 3
    inputs = nav.processor(text=[nav.prompt("go", 3, ())], images=images, return_tensors="pt")
    assert tuple(inputs["image_grid_thw"].shape) == (3, 3)  # one (t, h, w) row per image
    assert inputs["pixel_values"].shape[0] == 3 * 64  # 112x112 in 14 px patches


def test_generation_runs_for_real_and_reports_its_time(model_dir: Path) -> None:
    nav = QwenVLNavigator(QwenVLConfig(str(model_dir), max_new_tokens=8, min_new_tokens=8))
    reply = nav.infer(request(0))
    assert reply.timing["new_tokens"] == 8  # random weights: gibberish, but 8 real tokens
    assert reply.timing["prefill_s"] > 0 and reply.timing["decode_s"] > 0
    if not reply.readable:
        assert reply.units == ()  # garbage is a miss, never a random action


def test_forcing_and_parsing_with_a_fixed_answer(model_dir: Path) -> None:
    answers = iter(["turn left 30 degree, stop", "banana", "forward 25 cm"])
    nav = QwenVLNavigator(QwenVLConfig(str(model_dir), max_new_tokens=2),
                          text_hook=lambda prompt, text: next(answers))
    pending = (ActionUnit(Kind.FORWARD, 2),)
    first = nav.infer(request(0, pending))
    assert first.readable and first.units == (ActionUnit(Kind.TURN_LEFT, 2), STOP)
    second = nav.infer(request(1, pending))
    assert not second.readable and second.units == () and "banana" in second.text
    third = nav.infer(request(2))
    assert third.units == (FORWARD,)


def test_served_by_livevln_serve(model_dir: Path) -> None:
    from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
    from livevln.adapters.navigators.served import build_factory
    from livevln.adapters.transport.protocol import Reset
    from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread

    preset, factory = build_factory("hf-qwen-vl", "navida", {"model": str(model_dir)})
    server = NavigatorServer(ServerConfig("hf-qwen-vl", preset, factory, port=0,
                                          inputs=("rgb",)))
    with ServerThread(server) as running:
        nav = RemoteNavigator(RemoteConfig(running.url, request_timeout_s=30))
        welcome = nav.connect()
        assert welcome.inputs == ["rgb"] and welcome.supports_prefix
        nav.start_episode(Reset(instruction="go"))
        reply = nav.infer(request(0, (FORWARD,)))
    for key in ("prefill_s", "decode_s", "transport_s", "server_s"):
        assert reply.timing[key] >= 0, key
    assert reply.timing["server_s"] >= reply.timing["prefill_s"] + reply.timing["decode_s"]
    with pytest.raises(ConfigError, match="needs --model"):
        build_factory("hf-qwen-vl", "navida", {})
