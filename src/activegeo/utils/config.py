"""Settings dataclasses: one per command, the single source of its flags, presets and keys.

A field's docstring (the string literal under it) is its ``--help``; its metadata says what
kind of path it is: :data:`INPUT` (something the run reads: a required flag, and its
content, not its name, enters the run's key) or :data:`OUTPUT` (where the run writes: a
required flag, not keyed).  Everything else is a setting with a default; adding a field is
all it takes to get a flag (:mod:`activegeo.cli.flags`) and a place in the key.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import inspect
import json
import textwrap
from functools import cache
from pathlib import Path
from typing import Any

INPUT = {"path": "input"}
OUTPUT = {"path": "output"}
NOT_KEYED = {"resume"}
# switches added after runs were keyed, whose default computes what runs did before: at the
# default they stay out of a run's key, so the runs made before them stay valid
KEYED_WHEN_SET = {"mv_gate": False, "pose_prior": False, "epipolar": False, "ambiguous_share": 0.0,
                  "view_tracks": 0.0, "view_target": "oracle", "view_tau": 0.01, "gain_over": "best",
                  "view_frame": "absolute", "stop_target": "oracle", "stop_cost": None,
                  "advantage_scale": "group", "keep_sft": False,
                  "answer_overlap": 0.0, "policy": None, "visited": None}


def without_unset(settings: dict) -> dict:
    """``settings`` without the :data:`KEYED_WHEN_SET` switches that sit at their default."""
    return {k: v for k, v in settings.items() if not (k in KEYED_WHEN_SET and v == KEYED_WHEN_SET[k])}
SHARED_DOCS = {
    "lr": "Peak AdamW learning rate.",
    "warmup": "Linear warm-up optimizer steps before the cosine decay.",
    "weight_decay": "AdamW weight decay.",
    "grad_clip": "Gradient-norm clip.",
    "resume": "Continue from the run's latest checkpoint.",
    "val_prompt": "Prompt of the closed-loop val selection.",
    "val_max_episodes": "Bound the val episodes (whole scenes in a seeded order).",
    "eval_batch": "Episodes stepped together in the val evaluation.",
    "view_tracks": "With the pose prior, each later view's re-id match adds its cells' ground tracks to the "
                   "satellite prior at this weight (ours, PosePrior.view_tracks; 0 = off).",
}
"""The help of fields that several settings dataclasses share, when the field has none."""
"""Fields that change how a run is carried out, never what it computes."""


def input_path(default: str = "") -> Any:
    """A field naming something the run reads (see the module docstring)."""
    return dataclasses.field(default=default, metadata=INPUT)


def output_path() -> Any:
    """The field naming where the run writes."""
    return dataclasses.field(default="", metadata=OUTPUT)


def path_kind(f: dataclasses.Field) -> str | None:
    return f.metadata.get("path")


@cache
def field_docs(cls: type) -> dict[str, str]:
    """{field name: its docstring, folded to one line} of a dataclass and its bases
    (:data:`SHARED_DOCS` for a shared field without one)."""
    docs: dict[str, str] = {f.name: SHARED_DOCS[f.name] for f in dataclasses.fields(cls) if f.name in SHARED_DOCS}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:], strict=False):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(inspect.cleandoc(nxt.value.value).split())
    return docs


def jsonable(obj):
    """Dataclasses, tuples and paths -> plain JSON values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def settings_key(settings: dict) -> dict:
    """``{"key": sha256 of the canonical JSON, "settings": settings}``."""
    settings = jsonable(settings)
    blob = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    return {"key": hashlib.sha256(blob.encode()).hexdigest(), "settings": settings}


def describe_difference(before: dict | None, now: dict) -> str:
    """One phrase naming the first setting that differs, e.g. ``lr 0.001 -> 0.002 (and 1 more)``."""
    if before is None:
        return "made before runs were keyed by their settings"
    keys = [k for k in sorted(set(before) | set(now)) if before.get(k) != now.get(k)]
    if not keys:
        return "same settings, other key"
    first = keys[0]
    more = f" (and {len(keys) - 1} more)" if len(keys) > 1 else ""
    return f"{first} {_short(before.get(first))} -> {_short(now.get(first))}{more}"


def _short(value) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."
