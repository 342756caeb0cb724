"""Where the packages above `adaptac_collect` plug into a recording session without it importing them.

The viewer installs its curation-index labeller and its live view here when the CLI loads it
(`viewer.live.register`); a session uses whatever is installed and says so when something is missing.

- `label_episode(dataset_root, episode_path, label)`: record `label` ("success" | "failure") for the episode in
  the dataset's curation index.
- `open_live_view(mode, rig_info)`: a `MessageTap` that shows the session live (mode "native" or "web").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol


class MessageTap(Protocol):
    """Sees every message the recorder writes. `offer` must never block and never raise: a tap that cannot keep up
    drops its own copy (the recording is never slowed down). `data` is the message as written (serialized once, by
    the recorder), for a tap that passes it on."""

    def begin_episode(self, episode_path: Path, info, calibration: dict, hand_model_urdf: str | None,
                      joint_names: tuple[str, ...]) -> None: ...

    def offer(self, topic: str, message, data: bytes, log_time_ns: int) -> None: ...

    def end_episode(self) -> None: ...

    def close(self) -> None: ...


@dataclass
class SessionHooks:
    label_episode: Callable[[Path, Path, str], None] | None = None
    open_live_view: Callable[[str], MessageTap] | None = None


HOOKS = SessionHooks()
