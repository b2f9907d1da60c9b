"""Methods of a grid as typed buffer presets: a strategy name with ablation tags, ``cl+argpartition`` or
``random+gate+ramp``, each tag a set of ``BufferConfig`` field values.

One table (``TAGS``) answers both directions: what settings a method stands for (``method_settings``, and the
flags a run is started with, ``method_flags``) and which method a saved run's buffer config is (``method_of``, what
``apps.report`` names its rows by), so the two cannot drift apart.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from buffer.isb import BufferConfig
from buffer.strategies import CLUSTERING, STRATEGIES


@dataclass(frozen=True)
class Tag:
    """An ablation: ``settings`` (BufferConfig field -> value) for the strategies ``applies_to``."""

    name: str
    settings: dict[str, Any]
    applies_to: tuple[str, ...]
    doc: str


ISB_STRATEGIES = tuple(s for s in STRATEGIES if s != "none")
TAGS: tuple[Tag, ...] = (
    Tag(
        "accumulate",
        {"isb_mode": "accumulate"},
        ISB_STRATEGIES,
        "the ISB accumulates its selections in a FIFO",
    ),
    Tag("argpartition", {"cl_authors_argpartition": True}, ("cl",), "the authors' argpartition mining slip"),
    Tag("allanchors", {"cl_anchors": "all"}, ("cl",), "our SupCon-style CL loss, every positive an anchor"),
    Tag(
        "randomseeding", {"kmeans_seeding": "random"}, CLUSTERING, "k-means seeded at random, as the authors'"
    ),
    Tag(
        "warm",
        {"kmeans_warm_start": True},
        CLUSTERING,
        "k-means started from the previous selection's centres",
    ),
    Tag(
        "gate", {"isb_min_visited": 16384}, ISB_STRATEGIES, "remedy: the ISB used once V holds 16 384 states"
    ),
    Tag("ramp", {"isb_prob_ramp": 200}, ISB_STRATEGIES, "remedy: p ramped up over the first 200 selections"),
    Tag(
        "guard",
        {"isb_fail_guard": 1.0},
        ISB_STRATEGIES,
        "remedy: p cut while restarted episodes fail more often than nominal ones",
    ),
    Tag(
        "follow",
        {"isb_follow_success": True},
        ISB_STRATEGIES,
        "remedy: p scaled by the nominal episodes' success share",
    ),
)
"""In the order ``method_of`` appends them to a name."""
TAG_NAMES = {tag.name: tag for tag in TAGS}
DEFAULTS = BufferConfig()


def method_settings(method: str) -> dict[str, Any]:
    """The ``BufferConfig`` fields a method sets (``buffer`` and its tags' settings); a one-line ValueError for an
    unknown strategy or an unknown or inapplicable tag."""
    buffer, *tags = method.split("+")
    if buffer not in STRATEGIES:
        raise ValueError(f"unknown method {method!r}: buffer must be one of {', '.join(STRATEGIES)}")
    settings: dict[str, Any] = {"buffer": buffer}
    for name in tags:
        tag = TAG_NAMES.get(name)
        if tag is None or buffer not in tag.applies_to:
            raise ValueError(f"unknown or inapplicable tag {name!r} in method {method!r}")
        settings.update(tag.settings)
    return settings


def method_config(method: str, base: BufferConfig | None = None) -> BufferConfig:
    """``base`` (default: ``BufferConfig()``) with the method's settings."""
    return dataclasses.replace(base or DEFAULTS, **method_settings(method))


def method_flags(method: str) -> list[str]:
    """The train CLI's flags for the method's settings (the buffer's flags have no prefix): ``--buffer cl
    --cl-authors-argpartition`` and the like."""
    flags = []
    for name, value in method_settings(method).items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            flags.append(flag if value else "--no-" + flag[2:])
        else:
            flags += [flag, str(value)]
    return flags


def method_of(isb: dict) -> str:
    """The method of a saved buffer config (a run's config.json ``isb`` section, as a dict): its strategy and the
    tags whose settings differ from the defaults there (a field the file lacks has its default)."""
    buffer = isb.get("buffer", "none")
    name = buffer
    for tag in TAGS:
        if buffer in tag.applies_to and any(
            isb.get(k, getattr(DEFAULTS, k)) != getattr(DEFAULTS, k) for k in tag.settings
        ):
            name += f"+{tag.name}"
    return name
