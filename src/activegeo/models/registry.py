"""One entry point for every localizer architecture the trainer, checkpoints and engine know.

``architecture`` names: ``"mopt"`` (the MoPT / ActiveMoPT localizer, the default) and the
passive single-view baselines of :mod:`activegeo.models.baselines` (``"detgeo"``,
``"ocgnet"``, ``"recot"``, ``"trogeo"``).  ``build_model(**model.config)`` rebuilds the same
architecture, which is what a checkpoint stores.
"""

from __future__ import annotations

DEFAULT_ARCHITECTURE = "mopt"


def architectures() -> tuple[str, ...]:
    from activegeo.models.baselines import BASELINES

    return (DEFAULT_ARCHITECTURE, *BASELINES)


def architecture_of(model_or_config) -> str:
    """The architecture name of a built model or of its config dict (old checkpoints: mopt)."""
    config = model_or_config if isinstance(model_or_config, dict) else model_or_config.config
    return config.get("architecture", DEFAULT_ARCHITECTURE)


def is_multiview(model_or_config) -> bool:
    """Only MoPT updates its query with later views; the baselines are single-view."""
    return architecture_of(model_or_config) == DEFAULT_ARCHITECTURE


def _check_known(architecture: str) -> None:
    if architecture not in architectures():
        raise TypeError(f"unknown architecture {architecture!r} (choose from {', '.join(architectures())})")


def accepted_settings(architecture: str) -> set[str]:
    """The builder settings ``architecture`` knows (its DEFAULTS keys plus ``architecture``)."""
    _check_known(architecture)
    if architecture == DEFAULT_ARCHITECTURE:
        from activegeo.models.localizer import DEFAULTS

        return set(DEFAULTS)
    from activegeo.models.baselines import DEFAULTS

    return set(DEFAULTS[architecture]) | {"architecture"}


def merge_settings(schedule_model: dict, given: dict) -> dict:
    """A preset schedule's model settings under the user's: the schedule's sizes (e.g.
    ``tiny``'s small widths) carry over to any architecture that has them, the rest drop."""
    known = accepted_settings(given.get("architecture", DEFAULT_ARCHITECTURE))
    return {k: v for k, v in schedule_model.items() if k in known} | given


def build_model(**numbers):
    """``architecture`` (default mopt) + that builder's numbers -> model with ``.config``.
    TypeError for an unknown architecture or setting (callers turn it into a UserError)."""
    arch = numbers.pop("architecture", DEFAULT_ARCHITECTURE)
    _check_known(arch)
    if arch == DEFAULT_ARCHITECTURE:
        from activegeo.models.localizer import build_localizer

        return build_localizer(**numbers)
    from activegeo.models.baselines import build_baseline

    return build_baseline(arch, **numbers)
