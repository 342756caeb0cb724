"""The hand an episode shows: its attached URDF (or the built-in LEAP model when it has none) and the tactile pad
mounts on its links."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adaptac_collect.contract.reader import Episode
from retarget.hand_model import SIDES, LeapHandModel
from viewer.urdf_model import UrdfError, UrdfModel, parse_urdf


@dataclass
class HandView:
    model: UrdfModel
    source: str  # where the model came from, for the info panel
    pad_mounts: dict[str, tuple[str, np.ndarray]]  # pad -> (link, 4x4 pad frame in the link), pads on model links
    note: str = ""  # set when the viewer had to fall back


def hand_for_episode(episode: Episode) -> HandView:
    side = episode.info.hand_side if episode.info.hand_side in SIDES else "right"
    builtin = LeapHandModel(side)
    note = ""
    urdf = episode.hand_model_urdf
    model = None
    if urdf:
        try:
            model = parse_urdf(urdf)
            source = f"episode attachment ({model.name or 'unnamed robot'})"
        except UrdfError as exc:
            note = (f"the episode's hand model attachment does not parse ({exc}); showing the built-in LEAP "
                    f"{side} hand instead")
    else:
        note = (f"the episode has no hand model attachment; showing the built-in LEAP {side} hand "
                f"(LeapHandModel('{side}'))")
    if model is None:
        model = parse_urdf(builtin.urdf_xml())
        source = f"built-in LeapHandModel('{side}')"
    # Pads are part of the tactile layout contract (tactile_layout + the LEAP model's pad mounts); they are drawn on
    # whichever of their links the model has.
    links = set(model.links)
    pads = {pad: (link, T) for pad, (link, T) in builtin.pad_mounts().items() if link in links}
    return HandView(model, source, pads, note)
