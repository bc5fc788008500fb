"""Sub-commands added by later layers (DP study, training, comparison)."""


def add_commands(sub):
    return sub
