"""Config dataclasses <-> JSON, and the CLI every train app shares (tyro over the dataclass tree).

``--config FILE`` loads a saved config.json as the defaults; any other flag then overrides it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import tyro

T = TypeVar("T")


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Rebuild a (nested) config dataclass from ``to_dict`` output; unknown keys are a one-line error. A field
    the saved config lacks takes the class's ``SAVED_BEFORE`` value where it has one (what the code did before
    the field existed, so an older run plays and resumes as it trained), else its default."""
    hints = typing.get_type_hints(cls, include_extras=True)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {k: v for k, v in getattr(cls, "SAVED_BEFORE", {}).items() if k not in data}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value)
    return cls(**kwargs)


def _coerce(tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _coerce(typing.get_args(tp)[0], value)
    if dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return from_dict(tp, value)
    if tp is Path or (origin in (typing.Union, types.UnionType) and Path in typing.get_args(tp)):
        return None if value is None else Path(value)
    if origin is tuple and isinstance(value, list):
        return tuple(value)
    return value


def save_config(cfg: Any, path: Path) -> None:
    from learn.io import write_json

    write_json(path, to_dict(cfg))


def load_config(cls: type[T], path: Path) -> T:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read config {path}: {e}") from None
    return from_dict(cls, data)


def parse_cli(cls: type[T], argv: list[str] | None = None) -> T:
    """tyro over ``cls``. ``--config FILE`` supplies the defaults from a saved config.json; so does
    ``--resume RUN_DIR`` (its RUN_DIR/config.json), which also stays set on the result. Other flags override."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    default = None
    for flag in ("--config", "--resume"):
        if flag not in args:
            continue
        i = args.index(flag)
        if i + 1 >= len(args):
            raise SystemExit(f"error: {flag} needs a path")
        path = Path(args[i + 1])
        try:
            default = load_config(cls, path / "config.json" if flag == "--resume" else path)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        if flag == "--config":
            del args[i : i + 2]
    return cli(cls, args, default)


def cli(cls: type[T], args: list[str] | None = None, default: T | None = None) -> T:
    """tyro.cli, with its boxed parse errors turned into the one-line ``error: ...`` every app prints."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
            cfg = tyro.cli(cls, args=args, default=default)
    except SystemExit as e:
        if e.code in (0, None):  # --help
            sys.stdout.write(buf.getvalue())
            raise
        raise SystemExit(f"error: {tyro_message(buf.getvalue())}") from None
    sys.stdout.write(buf.getvalue())
    return cfg


def tyro_message(text: str) -> str:
    """The first message of a tyro error box (plain text when not on a terminal): the lines after its title up to
    the next rule, joined into one."""
    lines = [line.strip() for line in text.splitlines()]
    rule = lambda s: bool(s) and set(s) <= set("-─━╌")  # noqa: E731
    body = [s for s in lines if s]
    start = next((i + 1 for i, s in enumerate(body) if rule(s)), 0)
    message = []
    for s in body[start:]:
        if rule(s):
            break
        message.append(s)
    return " ".join(message) or (body[0] if body else "bad command-line arguments")
