"""The viewer's part in a live recording session: operator labels into the curation index, and (`LiveView`) the
session shown in Rerun while it records.

`register` is called when the CLI loads its commands; it installs both into `adaptac_collect.session.hooks`, so a
session reaches them without `adaptac_collect` importing the viewer.
"""

from __future__ import annotations

from pathlib import Path


def label_in_index(dataset_root: Path, episode_path: Path, label: str) -> None:
    """Store the operator's label for a just-recorded episode in the dataset's curation index (created if absent)."""
    from viewer.index import CurationIndex

    with CurationIndex(dataset_root) as index:
        index.label(episode_path, label)


def register(_sub) -> None:
    """No sub-command of its own: plugs the labeller and the live view into recording sessions."""
    from adaptac_collect.session.hooks import HOOKS

    HOOKS.label_episode = label_in_index
