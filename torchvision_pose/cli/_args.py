"""Argument types shared by the ``tvpose`` subcommands."""

from __future__ import annotations

import argparse
from typing import Callable


def _int_at_least(lowest: int, kind: str) -> Callable[[str], int]:
    # An argparse type: an integer >= lowest; the error names what was given.
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a {kind} integer, instead got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be a {kind} integer, instead got {value}")
        return value

    parse.__name__ = f"{kind.replace('-', '_')}_int"  # argparse names the type in some messages
    return parse


#: An ``argparse`` type: an integer >= 1 (the error names what was given).
positive_int = _int_at_least(1, "positive")
#: An ``argparse`` type: an integer >= 0 (the error names what was given).
non_negative_int = _int_at_least(0, "non-negative")
