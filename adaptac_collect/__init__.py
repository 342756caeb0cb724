"""adaptac_collect: the episode contract, devices (real, sim, replay), the recorder and the recording CLI."""

__version__ = "0.1.0"
