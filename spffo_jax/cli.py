"""Command lines built from dataclasses: one field, one flag, with its default, help and choices.

    @dataclasses.dataclass
    class Args:
        task: str = arg(help="a task", choices=("ant", "biped"), required=True)
        seeds: tuple[int, ...] = arg((0,), help="training seeds")
        resume: bool = arg(False, help="continue the run")

    args = parse(Args, argv, prog="spffo experiment", description="...")

Types: int, float, str, bool (a switch; a field that defaults to True gets `--no-<name>`),
`X | None`, and `tuple[X, ...]` (one or more values). Every flag's help ends with its default,
so `--help` shows what a run does without reading the code. The `spffo` console command
(`spffo train`, `spffo experiment`, ...) dispatches to each entry point's `main(argv)`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from typing import Any, Sequence

_MISSING = dataclasses.MISSING


def arg(default: Any = _MISSING, *, help: str, choices: Sequence | None = None, metavar: str | None = None,
        required: bool = False, flag: str | None = None):
    """A dataclass field that is also a command-line flag."""
    meta = {"help": help, "choices": choices, "metavar": metavar, "required": required, "flag": flag}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    return dataclasses.field(default=None if default is _MISSING else default, metadata=meta)


def _unwrap(tp):
    """(base type, optional, many) of a field's annotation."""
    optional, many = False, False
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional, tp = True, args[0]
        origin = typing.get_origin(tp)
    if origin is tuple:
        many, tp = True, typing.get_args(tp)[0]
    return tp, optional, many


def _fmt_default(value) -> str:
    if isinstance(value, tuple):
        return " ".join(map(str, value)) if value else "(none)"
    return "(unset)" if value is None else str(value)


def parser_for(cls, prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if "help" not in meta:
            continue
        name = meta.get("flag") or "--" + f.name.replace("_", "-")
        tp, optional, many = _unwrap(hints[f.name])
        default = f.default if f.default is not _MISSING else f.default_factory()  # type: ignore[misc]
        if tp is bool and not optional:
            if default:
                p.add_argument("--no-" + name[2:], dest=f.name, action="store_false",
                               help=f"{meta['help']} (on by default; this switches it off)")
            else:
                p.add_argument(name, dest=f.name, action="store_true", help=f"{meta['help']} (off by default)")
            continue
        kwargs: dict[str, Any] = {"dest": f.name, "help": meta["help"], "metavar": meta.get("metavar")}
        if tp is bool:  # bool | None: an explicit on/off beside the automatic default
            kwargs.update(type=_parse_bool, metavar=meta.get("metavar") or "{on,off}")
        else:
            kwargs["type"] = tp
        if meta.get("choices"):  # argparse lists them beside the flag
            kwargs["choices"] = list(meta["choices"])
            kwargs.pop("metavar")
        if many:
            kwargs["nargs"] = "+"
        if meta.get("required"):
            kwargs["required"] = True
        else:
            kwargs["default"] = default
            if default is not None:  # an unset default's help says what happens instead
                kwargs["help"] += f" [default: {_fmt_default(default)}]"
        p.add_argument(name, **kwargs)
    return p


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("on", "true", "yes", "1"):
        return True
    if low in ("off", "false", "no", "0"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not on or off")


def fail(message: str) -> int:
    """Bad input, told the commands' one way: one `error:` line on stderr; returns exit status 2."""
    print(f"error: {message}", file=sys.stderr)
    return 2


class UsageExit(Exception):
    """argparse refused the arguments (it has printed why); `code` is its exit status."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def parse(cls, argv=None, prog: str | None = None, description: str = ""):
    """An instance of `cls` from `argv`. Bad arguments (and --help) raise UsageExit with argparse's
    status, so a caller's main() can return it rather than exit the interpreter."""
    try:
        ns = parser_for(cls, prog or cls.__name__, description).parse_args(argv)
    except SystemExit as e:
        raise UsageExit(int(e.code or 0)) from None
    values = {}
    for f in dataclasses.fields(cls):
        if hasattr(ns, f.name):
            v = getattr(ns, f.name)
            values[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**values)


# --------------------------------------------------------------------------- the `spffo` command

COMMANDS = {
    "train": ("spffo_jax.training.train", "fit SPFFO on a demonstrations file (npz, minari:<id>, D4RL-style hdf5)"),
    "experiment": ("spffo_jax.pipeline.experiment", "fit any method on a task's demos and evaluate it in the MJX env"),
    "sweep": ("spffo_jax.pipeline.sweep", "the same experiment for several methods and seeds, resumable"),
    "table": ("spffo_jax.reporting.tables", "Table 2, the fidelity table, the biped report and the figures"),
    "demos": ("spffo_jax.data.demos", "regenerate the demonstration datasets from the experts"),
}


#: Commands that step MJX envs in large batches (evaluation rollouts, expert demos).
MJX_COMMANDS = ("experiment", "sweep", "demos")


def pin_if_lapack_can_deadlock(command: str, log=print) -> bool:
    """Pin this process to one CPU core where jaxlib's LAPACK kernels can deadlock; True if pinned.

    Why: jaxlib 0.10 splits a large batched LAPACK call (MJX's Cholesky factorisations) into
    tasks on XLA's CPU thread pool and waits for them on a thread of that same pool. With two
    threads, two such calls running side by side in one step take both threads, and no thread
    is left to run their tasks: the process waits forever at 0% CPU. This happened to the biped's
    5-seed x 64-episode evaluation on a 2-core machine. jaxlib 0.11 runs these calls inline
    (open-source builds no longer split them), and with one thread jaxlib 0.10 does too, so on
    jaxlib < 0.11 with 2 usable cores the MJX commands run on one core: slower, never
    stuck. Only before JAX creates its CPU client (the pool's size is fixed then): a process that
    already runs JAX is left as it is.
    SPFFO_LAPACK_PIN=0 turns it off."""
    import os
    from importlib.metadata import PackageNotFoundError, version

    if command not in MJX_COMMANDS or os.environ.get("SPFFO_LAPACK_PIN", "1") == "0":
        return False
    if "jax" in sys.modules:  # a caller that already runs JAX (a test, a notebook): too late to help
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return False
    if not hasattr(os, "sched_getaffinity"):
        return False
    try:
        major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return False
    cores = sorted(os.sched_getaffinity(0))
    if (major, minor) >= (0, 11) or len(cores) != 2:  # one core: the pool has one thread already
        return False
    os.sched_setaffinity(0, {cores[-1]})
    log(f"spffo {command}: jaxlib {major}.{minor} on {len(cores)} cores: running on core {cores[-1]} only, as "
        "jaxlib < 0.11's batched LAPACK calls can deadlock XLA's 2-thread pool (SPFFO_LAPACK_PIN=0 to run on both)")
    return True


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    usage = "usage: spffo {" + ",".join(COMMANDS) + "} [options]   (spffo <command> --help for its options)\n\n" + \
        "\n".join(f"  {name:<11} {text}" for name, (_, text) in COMMANDS.items())
    if not argv or argv[0] in ("-h", "--help"):
        print(usage)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"spffo: unknown command {command!r}\n\n{usage}", file=sys.stderr)
        return 2
    import importlib

    pin_if_lapack_can_deadlock(command, log=lambda m: print(m, file=sys.stderr))
    module = importlib.import_module(COMMANDS[command][0])
    try:
        return int(module.main(rest) or 0)
    except UsageExit as e:
        return e.code


if __name__ == "__main__":
    sys.exit(main())
