"""`adaptac-collect`: the one entry point; each sub-command module only parses and prints."""

from adaptac_collect.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
