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
    """A config dataclass as nested plain dicts (what config.json holds)."""
    return dataclasses.asdict(cfg)


def from_dict(
    cls: type[T], data: dict[str, Any], base: T | None = None, saved: bool = True, where: str = ""
) -> T:
    """Rebuild a (nested) config dataclass from ``to_dict`` output, or from a partial file of some of its fields,
    onto ``base`` (default: ``cls()``, the defaults the CLI starts from, so a task's own PPO and buffer defaults
    stay where a file names only some of their fields). Every value is checked against its field's type, and an
    unknown key or a wrong type is a one-line ValueError naming the field. With ``saved`` (a run's config.json)
    a field the file lacks takes the class's ``SAVED_BEFORE`` value where it has one (what the code did before
    the field existed, so an older run plays and resumes as it trained)."""
    if not isinstance(data, dict):
        raise ValueError(f"config {where or 'file'}: expected an object of fields, got {_show(data)}")
    base = cls() if base is None else base
    hints = typing.get_type_hints(cls, include_extras=True)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {k: v for k, v in getattr(cls, "SAVED_BEFORE", {}).items() if k not in data} if saved else {}
    for name, value in data.items():
        field = f"{where}.{name}" if where else name
        kwargs[name] = _coerce(hints[name], value, field, getattr(base, name), saved)
    return dataclasses.replace(base, **kwargs)


def _show(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


def _coerce(tp: Any, value: Any, field: str, base: Any = None, saved: bool = True) -> Any:
    """``value`` (JSON) as a value of type ``tp`` for config field ``field``; a one-line ValueError when it is not
    one. ``base``: the field's current value (a nested section merges onto it)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Annotated:
        return _coerce(args[0], value, field, base, saved)
    if dataclasses.is_dataclass(tp):
        section = base if dataclasses.is_dataclass(base) else None
        return from_dict(tp, value, section, saved, field)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(option, value, field, base, saved)
            except ValueError:
                continue
        raise ValueError(f"config field {field}: expected {_describe(tp)}, got {_show(value)}")
    ok, out = _scalar(tp, origin, args, value, field)
    if not ok:
        raise ValueError(f"config field {field}: expected {_describe(tp)}, got {_show(value)}")
    return out


def _scalar(tp: Any, origin: Any, args: tuple, value: Any, field: str) -> tuple[bool, Any]:
    """(whether ``value`` is a ``tp``, the value as one) for the non-section types of the configs."""
    if tp is Any or tp is dict or origin is dict:
        return True, value
    if tp is bool:
        return isinstance(value, bool), value
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if tp is float:
        number = isinstance(value, int | float) and not isinstance(value, bool)
        return number, float(value) if number else value
    if tp is str:
        return isinstance(value, str), value
    if tp is Path:
        return isinstance(value, str | Path), Path(value) if isinstance(value, str | Path) else value
    if origin is typing.Literal:
        return value in args, value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            return False, value
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                return False, value
            items = [_coerce(a, v, f"{field}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))]
        else:
            item = args[0] if args else Any
            items = [_coerce(item, v, f"{field}[{i}]") for i, v in enumerate(value)]
        return True, tuple(items) if origin is tuple else items
    return True, value  # a type the configs do not use: taken as it is


def _describe(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Annotated:
        return _describe(args[0])
    if origin in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _describe(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        inner = _describe(args[0]) if args else "any"
        return f"a list of {inner}" if not args or args[-1] is Ellipsis else f"a list of {len(args)} values"
    if origin is list:
        return f"a list of {_describe(args[0]) if args else 'any'}"
    if tp is Path:
        return "a path (a string)"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(tp, str(tp))


def save_config(cfg: Any, path: Path) -> None:
    """Write ``cfg`` as JSON to ``path``, atomically."""
    from learn.io import write_json

    write_json(path, to_dict(cfg))


def load_config(cls: type[T], path: Path, saved: bool = True) -> T:
    """A config file onto the class's defaults (``from_dict``); ``saved``: a run's own config.json (False: a
    user's file, for ``--config``)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read config {path}: {e}") from None
    return from_dict(cls, data, saved=saved)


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
            resume = flag == "--resume"
            default = load_config(cls, path / "config.json" if resume else path, saved=resume)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        if flag == "--config":
            del args[i : i + 2]
    doc = (cls.__doc__ or cls.__name__).strip()
    extra = (
        "--config FILE: start from a config file (a run's config.json, or some of its fields), merged onto "
        "these defaults; --resume RUN_DIR: continue a run (its config.json gives the defaults)."
    )
    return cli(cls, args, default, description=f"{doc}\n\n{extra}")


def cli(
    cls: type[T], args: list[str] | None = None, default: T | None = None, description: str | None = None
) -> T:
    """tyro.cli, with its boxed parse errors turned into the one-line ``error: ...`` every app prints; the usage
    line names the app as it is run (``python -m apps.train_drone``, ``program_name``)."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
            cfg = tyro.cli(cls, args=args, default=default, prog=program_name(), description=description)
    except SystemExit as e:
        if e.code in (0, None):  # --help
            sys.stdout.write(buf.getvalue())
            raise
        raise SystemExit(f"error: {tyro_message(buf.getvalue())}") from None
    sys.stdout.write(buf.getvalue())
    return cfg


def program_name() -> str | None:
    """``python -m PACKAGE.MODULE`` when this process runs a module of this project by path or with ``-m`` (what
    ``sys.argv[0]`` holds then), else None (tyro's own default)."""
    script = Path(sys.argv[0]) if sys.argv and sys.argv[0] else None
    root = Path(__file__).resolve().parents[1]
    if script is None or script.suffix != ".py" or not script.exists():
        return None
    try:
        module = script.resolve().relative_to(root).with_suffix("")
    except ValueError:
        return None
    return f"python -m {'.'.join(module.parts)}"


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
