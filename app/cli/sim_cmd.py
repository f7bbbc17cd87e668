"""Placeholder: this command group is not written yet."""


def register(sub) -> None:  # noqa: D103
    pass
