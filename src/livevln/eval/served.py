"""The embedded world's oracle as a servable navigator (``livevln serve --navigator oracle``).

It needs the world and evaluation's world cache (``eval.world_runner``), and the adapters import
nothing above them: so it lives here and is registered into ``adapters.navigators.served`` when
this module is imported (the CLI's ``serve`` and ``loopback`` import it; a Ray Serve replica
imports it when it unpickles ``oracle_factory`` from its spec). Importing it loads no simulator:
the world is imported when a server builds the factory.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from livevln.adapters.navigators.served import register
from livevln.adapters.transport.protocol import Reset
from livevln.core.errors import EpisodeError
from livevln.core.variants import NavigatorPreset
from livevln.ports.navigator import Navigator, NavReply, NavRequest, Observation


class _WirePoseOracle:
    """The oracle behind the wire: the frame's pose arrives as [x, y, yaw]."""

    def __init__(self, inner: Navigator) -> None:
        self.inner = inner

    def reset(self) -> None:
        self.inner.reset()

    def infer(self, request: NavRequest) -> NavReply:
        from livevln.world.sim import Pose

        frame = dict(request.observation.frame)
        pose = frame.get("pose")
        if not isinstance(pose, list | tuple) or len(pose) != 3:
            return NavReply(request.round, (), readable=False, text="frame has no pose")
        frame["pose"] = Pose(float(pose[0]), float(pose[1]), float(pose[2]))
        obs = Observation(request.round, request.observation.t, frame,
                          request.observation.steps_since_last)
        return self.inner.infer(NavRequest(request.round, obs, request.pending,
                                           request.progress, request.instruction))


def oracle_factory(preset: NavigatorPreset, options: dict[str, Any]
                   ) -> Callable[[Reset], Navigator]:
    """The embedded oracle: needs the episode (scene seed, goal) in the reset."""
    from livevln.adapters.navigators.oracle import OracleNavigator
    from livevln.eval.world_runner import WorldCache, WorldConfig, episode_seed
    from livevln.world.episodes import parse_episode

    cache = WorldCache(WorldConfig())
    lock = threading.Lock()

    def build(reset: Reset) -> Navigator:
        if not reset.episode:
            raise EpisodeError("the oracle needs the episode in the reset message")
        episode = parse_episode(reset.episode, "reset", 0)
        seed = episode_seed(reset.seed, reset.index)
        with lock:  # the cache is shared by the sessions' worker threads
            world = cache.world(episode)
            _, belief, plan = cache.fields(episode, seed)
        oracle = OracleNavigator(world, belief, preset, cache.config.oracle, seed=seed,
                                 plan=plan)
        return _WirePoseOracle(oracle)

    return build


register("oracle", oracle_factory, ("pose",), first=True)
