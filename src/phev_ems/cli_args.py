"""Argument types and the parser class shared by the ``phev-ems`` sub-commands."""

from __future__ import annotations

import argparse

from .errors import InputError


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line with exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def int_list(text: str) -> list[int]:
    """Comma-separated integers >= 3 (grid sizes)."""
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"expected a comma-separated list of integers, got {text!r}") from None
    if not vals or min(vals) < 3:
        raise InputError(f"grid sizes must be integers >= 3, got {text!r}")
    return vals


def seed_list(text: str) -> list[int]:
    """Comma-separated distinct non-negative integers (training seeds)."""
    try:
        seeds = [int(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise InputError(f"--seeds must be comma-separated integers, got {text!r}") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds must be distinct non-negative integers, got {text!r}")
    return seeds
