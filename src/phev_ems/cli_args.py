"""Argument types and the parser class shared by the ``phev-ems`` sub-commands."""

from __future__ import annotations

import argparse

from .errors import InputError


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Help that shows every flag's default (but None and False, which mean "off")."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            text += " (default: %(default)s)"
        return text


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line with exit status 2 and whose help shows the
    defaults."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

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


def experiment_list(text: str, defaults: dict) -> tuple:
    """``NAME[:REPEAT][,NAME[:REPEAT]...]`` as ((name, repeat), ...); a name without a repeat
    takes its repeat from ``defaults`` (the paper's experiments), else 1."""
    out = []
    for item in (x.strip() for x in str(text).split(",")):
        if not item:
            continue
        name, _, rep = item.partition(":")
        try:
            repeat = int(rep) if rep else int(defaults.get(name.lower(), 1))
        except ValueError:
            raise InputError(f"--cycle: repeat of {name!r} must be an integer, got {rep!r}"
                             ) from None
        if repeat < 1:
            raise InputError(f"--cycle: repeat of {name!r} must be >= 1, got {repeat}")
        out.append((name, repeat))
    if not out:
        raise InputError(f"--cycle needs at least one cycle name, got {text!r}")
    return tuple(out)
