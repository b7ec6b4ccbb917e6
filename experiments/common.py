"""Shared command-line plumbing for the experiments: config overrides and data-source selection."""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import logging
import math
import os
import signal
import statistics
import sys
import time
import traceback
import zipfile
from pathlib import Path

from gmonet_jax.arguments import bound_problem, parse_number
from gmonet_jax.config import Config, apply_override, get_config, validate_config
from gmonet_jax.errors import InputError, UnsafePickleError
from gmonet_jax.paths import shared_data_dir
from gmonet_jax.pretrained import SHIPPED, is_shipped_name


class _LazyModule:
    """Stands for a module until one of its attributes is read, then imports it (see :func:`lazy`). Setting or
    deleting an attribute acts on the module itself, so a test's ``monkeypatch.setattr(cmd.np, ...)`` patches
    numpy as it would through a plain import."""

    __slots__ = ("_name", "_module")

    def __init__(self, name: str):
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_module", None)

    def _load(self):
        if self._module is None:
            object.__setattr__(self, "_module", importlib.import_module(self._name))
        return self._module

    def __getattr__(self, attr: str):
        if attr in _LazyModule.__slots__:  # unset: a copy made without __init__ (no recursion)
            raise AttributeError(attr)
        return getattr(self._load(), attr)

    def __setattr__(self, attr: str, value) -> None:
        setattr(self._load(), attr, value)

    def __delattr__(self, attr: str) -> None:
        delattr(self._load(), attr)

    def __repr__(self) -> str:
        return f"<lazy module {self._name!r}{' (not imported yet)' if self._module is None else ''}>"


def lazy(name: str):
    """The module ``name``, imported when one of its attributes is first read: a command binds its heavy modules
    at the top with it (``np = lazy("numpy")``), so that ``--help`` answers without importing them (the import
    rule of experiments/__init__.py)."""
    return _LazyModule(name)


checkpoints, distributed = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.distributed")
jax = lazy("jax")


def median_times(fn, repeats: int, *, warm_up: bool = True, block: bool = True) -> tuple[float, float]:
    """The benchmarks' one timer: median wall-clock and median process CPU seconds (all threads) of ``repeats``
    calls of ``fn()``, after one untimed call when ``warm_up`` (compiling); ``block``: wait for JAX's result."""

    def call():
        out = fn()
        return jax.block_until_ready(out) if block else out

    if warm_up:
        call()
    walls, cpus = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        call()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def comma_list(cast, what: str, minimum=None, allow_empty: bool = False):
    """argparse type: a comma-separated list of ``cast`` values (e.g. ``comma_list(int, "integers", 1)``);
    ``minimum``: every value must be >= it; ``allow_empty``: "" gives ()."""

    def parse(text: str) -> tuple:
        try:
            vals = tuple(cast(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
        if not vals and not allow_empty:
            raise argparse.ArgumentTypeError("empty list")
        if minimum is not None and any(v < minimum for v in vals):
            raise argparse.ArgumentTypeError(f"every value must be >= {minimum}, got {text!r}")
        return vals

    return parse


def number(cast=float, *, minimum=None, maximum=None, exclusive_min: bool = False):
    """argparse type: a finite ``cast`` (int or float) in [minimum, maximum] ((minimum, ...] if exclusive_min).

    argparse puts the option's name in front of the message, e.g. ``argument --fpfh-voxel: must be > 0, got 0``."""

    def parse(text: str):
        value = parse_number(text, cast)
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        problem = bound_problem(value, minimum, maximum, exclusive_min, shown=text)
        if problem is not None:
            raise argparse.ArgumentTypeError(problem)
        return value

    return parse


positive_float = number(float, minimum=0, exclusive_min=True)
nonneg_float = number(float, minimum=0)
positive_int = number(int, minimum=1)
nonneg_int = number(int, minimum=0)
probability = number(float, minimum=0, maximum=1, exclusive_min=True)
positive_int_list = comma_list(int, "integers", minimum=1)
nonneg_int_list = comma_list(int, "integers", minimum=0)


def labelled_path(what: str):
    """argparse type: ``LABEL=PATH`` -> (label, Path); ``what`` names the path in the message (``WORKDIR``)."""

    def parse(text: str) -> tuple[str, Path]:
        label, sep, path = text.partition("=")
        if not sep or not label or not path:
            raise argparse.ArgumentTypeError(f"expected LABEL={what}, got {text!r}")
        return label, Path(path)

    return parse


def add_verbose_arg(parser: argparse.ArgumentParser) -> None:
    """-v/--verbose (tracebacks, debug messages) and -q (warnings and errors only; also --quiet where the command
    does not define its own)."""
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="show debug messages and the full traceback of an error (by default a bad file or option "
                             "prints one line and exits with status 2)")
    flags = ["-q"] if "--quiet" in parser._option_string_actions else ["-q", "--quiet"]
    parser.add_argument(*flags, dest="log_quiet", action="store_true",
                        help="print only warnings and errors (the library's informational messages are hidden)")


class _BelowWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno < logging.WARNING


class _CurrentStream(logging.StreamHandler):
    """A handler writing to whatever ``sys.stdout`` / ``sys.stderr`` is at the time of the record (redirections and
    test captures made after the set-up are honoured)."""

    def __init__(self, name: str):
        super().__init__()
        self._name = name

    @property
    def stream(self):
        return getattr(sys, self._name)

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ assigns it; the current stream is always used
        pass


class _LowerLevel(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"{record.levelname.lower()}: {record.getMessage()}"


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    """The library logs through ``logging`` (one logger per module); a command shows its records as plain lines:
    information on stdout, ``warning: ...`` on stderr; -q keeps warnings only, -v adds debug messages."""
    out = _CurrentStream("stdout")
    out.addFilter(_BelowWarning())
    out.setFormatter(logging.Formatter("%(message)s"))
    err = _CurrentStream("stderr")
    err.setLevel(logging.WARNING)
    err.setFormatter(_LowerLevel())
    root = logging.getLogger("gmonet_jax")
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(out)
    root.addHandler(err)
    root.propagate = False  # other libraries (absl) configure the root logger: no second copy of each line
    root.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)


#: exceptions that mean bad input or environment (a file, an option, a folder), not a bug in gmonet_jax
USER_ERRORS = (InputError, OSError, zipfile.BadZipFile, UnsafePickleError)


class UserExit(SystemExit):
    """Exit status 2 after a user error; ``str()`` is the message (what the command printed on stderr)."""

    def __init__(self, message: str):
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


def command(main):
    """Decorate a command's ``main(argv)``: a user error (``InputError``, ``OSError``, a refused pickle, a
    broken archive, ``SystemExit("message")``) prints ``prog: error: message`` on stderr and exits with status 2;
    ``-v``/``--verbose`` shows the traceback instead. In a multi-process run, a collective that failed because
    another process died prints one line and exits 3 at once. Other exceptions are bugs and keep their
    traceback."""
    @functools.wraps(main)
    def run(argv=None):
        module = main.__module__ if main.__module__ != "__main__" else Path(sys.argv[0]).stem
        prog = "python -m experiments." + module.rsplit(".", 1)[-1]
        args = list(sys.argv[1:] if argv is None else argv)
        verbose = "-v" in args or "--verbose" in args
        setup_logging(verbose, quiet="-q" in args or "--quiet" in args)
        try:
            return main(argv)
        except UserExit:
            raise
        except KeyboardInterrupt as e:  # Ctrl-C: one line (where a training run stopped and how to go on)
            if verbose:
                raise
            print(f"{prog}: {str(e) or 'interrupted'}", file=sys.stderr)
            raise SystemExit(130) from None
        except SystemExit as e:
            if not isinstance(e.code, str):
                raise
            message = e.code
        except USER_ERRORS as e:
            if verbose:
                raise
            message = str(e) or type(e).__name__
            if isinstance(e, OSError) and e.filename is not None and str(e.filename) not in message:
                message = f"{e.filename}: {message}"
        except Exception as e:
            distributed.exit_if_peer_lost(e, prog)  # another process of a multi-process run died: say so, exit 3
            raise
        if verbose:
            traceback.print_exc()
        message = message[len("error: "):] if message.startswith("error: ") else message
        print(f"{prog}: error: {message}", file=sys.stderr)
        distributed.exit_now(2)  # several processes: no shutdown barrier with peers that may not come
        raise UserExit(message) from None

    return run


def json_ready(obj):
    """``obj`` with every NaN / Inf float replaced by None (JSON has no NaN: results files hold null instead)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v) for v in obj]
    return obj


def write_output(path: Path, text: str, option: str, *, results: bool = False) -> None:
    """Write ``text`` to ``path`` atomically (a temporary file beside it, then a rename: an interrupted write
    never leaves half a file). A failure (a full disk, a vanished folder) names ``option`` and the file; with
    ``results`` the text is printed on stdout first, so the results of a long run are not lost with the file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if results:
            print(f"could not write {option} {path}; the results follow on stdout", file=sys.stderr)
            print(text)
        raise SystemExit(f"{option} {path}: could not write the file ({e.strerror or e})") from None


def write_json(path: Path, data, *, indent: int = 1, option: str = "--json") -> None:
    """``data`` as JSON into ``path`` with :func:`write_output` (atomic; the results go to stdout when the file
    cannot be written), then ``wrote PATH`` on stdout."""
    write_output(path, json.dumps(data, indent=indent), option, results=True)
    print(f"wrote {path}")


def check_checkpoint_arg(checkpoint: Path) -> None:
    """``--checkpoint``: an existing file or folder, or the name of a shipped model (``gmonet_jax.pretrained``)."""
    if not checkpoint.exists() and not is_shipped_name(checkpoint):
        raise SystemExit(f"--checkpoint {checkpoint}: no such file or folder, nor a shipped model "
                         f"({', '.join(sorted(SHIPPED))})")


def check_output_file(path: Path | None, option: str) -> None:
    """Fail before any work when ``path`` cannot be written as a file (a folder, a parent that is a file, a
    read-only place); creates the parent folder."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise SystemExit(f"{option} {path}: is a folder; give a file path")
    check_output_dir(path.parent if str(path.parent) else Path("."), option, shown=path)


def check_output_dir(path: Path, option: str, shown: Path | None = None) -> None:
    """Fail before any work when ``path`` cannot be a writable folder (a file on the way, read-only); creates it.
    Messages name ``option`` and ``shown`` (default ``path``)."""
    path = Path(path)
    shown = path if shown is None else shown
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise SystemExit(f"{option} {shown}: {p} is a file, not a folder")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"  # os.access says yes to root on a read-only filesystem
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise SystemExit(f"{option} {shown}: {path} is not a writable folder ({e.strerror or e})") from None


def add_override_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
        help="override a config field, e.g. --set train.learning_rate=1e-3 --set loss.use_pgm=false "
             "--set eval.samples=1000,250 (repeatable). The value is parsed to the field's type: booleans "
             "true/false/1/0, integers, finite numbers, comma lists for tuples, none where the field allows it; "
             "it is checked (e.g. a positive voxel, batch size >= 1) before any work starts")


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    """Apply ``section.field=value`` strings, each parsed to the field's declared type (errors name the option)."""
    for item in overrides:
        cfg = apply_override(cfg, item)
    return cfg


def checkpoint_or_preset(checkpoint, preset: str, overrides: list[str]):
    """(params, config) of ``checkpoint`` (its stored config, with the ``--set`` overrides) when one is given,
    else (None, the preset's config with the overrides): the "measure at trained or initial parameters" choice
    of the analysis commands."""
    if checkpoint is None:
        return None, build_config(preset, overrides)
    params, stored, _ = checkpoints.load_checkpoint_params(checkpoint)
    return params, apply_overrides(stored, overrides)


def build_config(preset: str, overrides: list[str], epochs: int | None = None, extra_presets=None) -> Config:
    """Preset (``extra_presets``: command-specific name -> factory, tried first) + overrides + epochs."""
    extra = extra_presets or {}
    try:
        cfg = extra[preset]() if preset in extra else get_config(preset)
    except ValueError as e:
        more = f" (or one of {sorted(extra)})" if extra else ""
        raise SystemExit(f"--preset: {e}{more}") from None
    cfg = apply_overrides(cfg, overrides)
    if epochs is not None:
        if epochs < 1:
            raise SystemExit(f"--epochs must be >= 1, got {epochs}")
        cfg = cfg.replace(train=cfg.train.replace(epochs=epochs))
    return validate_config(cfg, source=f"--preset {cfg.name}" + (" with --set" if overrides else ""))


def looks_like_3dmatch(root: Path) -> bool:
    return (root / "metadata").is_dir() and (root / "data").is_dir()


def shout(lines: list[str], log=print) -> None:
    """A boxed, impossible-to-miss message."""
    width = max(len(line) for line in lines) + 4
    log("=" * width)
    for line in lines:
        log(f"| {line.ljust(width - 4)} |")
    log("=" * width)


def add_workdir_args(parser: argparse.ArgumentParser) -> None:
    """--resume / --overwrite, shared by the training commands."""
    parser.add_argument("--resume", action="store_true",
                        help="continue from the newest intact checkpoint in --workdir (same preset and model "
                             "options; a broken newest step is skipped with a message)")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete an earlier run in --workdir (its checkpoints and metrics) and start afresh; "
                             "without it (or --resume) such a workdir is refused")


def add_training_args(p: argparse.ArgumentParser, name: str, *, cache_what: str, train_pairs_note: str = "") -> None:
    """The options both training commands share (after each command's own --data-root, --preset, validation and
    evaluation options): data folders, --workdir with --resume / --overwrite, the step and pair limits, loader
    workers, progress, the multi-process options, --set and -v / -q."""
    p.add_argument("--pairs", type=Path, help="folder of npz pair files to train (and validate) on instead")
    p.add_argument("--synthetic-root", type=Path, default=None,
                   help=f"where the synthetic {cache_what} is cached (default $GMONET_CACHE or ~/.cache/gmonet_jax)")
    p.add_argument("--workdir", type=Path, default=Path(f"runs/{name}"),
                   help=f"output folder: metrics, curves, checkpoints (default runs/{name})")
    add_workdir_args(p)
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="stop after this many optimizer steps in total")
    p.add_argument("--epochs", type=positive_int, default=None, help="override train.epochs")
    p.add_argument("--max-train-pairs", type=positive_int, default=None,
                   help="train on N pairs spread over the training split (= --set train.train_pairs=N"
                        f"{train_pairs_note})")
    p.add_argument("--no-eval", action="store_true", help="skip the final test-split evaluation")
    p.add_argument("--workers", type=nonneg_int, default=2, help="data loader workers (default 2; 0: in-process)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--kill-after-step", type=int, default=None, help=argparse.SUPPRESS)  # tests: SIGKILL self
    p.add_argument("--kill-process", type=int, default=None, help=argparse.SUPPRESS)  # tests: only this process
    add_distributed_args(p)
    add_override_args(p)
    add_verbose_arg(p)


def check_workdir(args) -> None:
    """Before any work: the workdir is writable, and an earlier run in it is neither mixed nor lost (the same
    refusal ``train_and_evaluate`` makes, made before data generation and compilation)."""
    if args.resume and args.overwrite:
        raise SystemExit("--resume and --overwrite exclude each other")
    check_output_dir(args.workdir, "--workdir")
    if not args.overwrite:
        checkpoints.prepare_workdir(args.workdir, resume=args.resume, overwrite=False)


def add_distributed_args(p: argparse.ArgumentParser) -> None:
    """The multi-process options (all three of --coordinator / --num-processes / --process-id, or none)."""
    g = p.add_argument_group(
        "several processes (JAX's multi-process runtime; docs: README 'Several GPUs / several hosts')")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="address of process 0's coordinator; with --num-processes and --process-id. Without them, "
                        "a cluster JAX recognises (SLURM, Open MPI) is detected, else one process runs")
    g.add_argument("--num-processes", type=positive_int, metavar="N", help="number of processes in the run")
    g.add_argument("--process-id", type=nonneg_int, metavar="I", help="this process's index, 0 .. N-1")
    g.add_argument("--local-processes", type=positive_int, metavar="N",
                   help="start N copies of this command on this machine, wired to a local coordinator (one CPU "
                        "device or GPU each); when one fails, the others are stopped")


def start_distributed(args, module: str, argv: list[str] | None, timeout_s: int = 300) -> int | None:
    """Join JAX's multi-process runtime as the options say. ``--local-processes N``: launch N copies of
    ``module`` with the same options and return their exit status (the caller returns it); otherwise start the
    runtime (or stay one process) and return None."""
    if args.local_processes is not None:
        if args.coordinator is not None or args.process_id is not None or args.num_processes is not None:
            raise SystemExit("--local-processes starts its own coordinator; drop --coordinator, --num-processes "
                             "and --process-id")
        argv = list(sys.argv[1:] if argv is None else argv)
        return distributed.launch_local(args.local_processes, module, distributed.without_local_option(argv))
    distributed.initialize(args.coordinator, args.num_processes, args.process_id, timeout_s=timeout_s)
    if distributed.process_count() > 1:
        distributed.stop_on_sigterm()  # the launcher's SIGTERM: a clean exit (loaders free their shared memory)
    return None


def first_on_primary(fn):
    """``fn()`` on process 0, then on the others (e.g. generating a dataset cache that the others then find)."""
    out = fn() if distributed.is_primary() else None
    distributed.barrier("gmonet-first-on-primary")
    return out if distributed.is_primary() else fn()


def kill_hook(args, process_index: int):
    """The tests' hidden ``--kill-after-step N [--kill-process I]``: an ``on_step`` that SIGKILLs this process
    (only process I, when given) after step N's checkpoint has landed, like a killed job; None without it."""
    if args.kill_after_step is None or (args.kill_process is not None and args.kill_process != process_index):
        return None

    def on_step(step, ckpt):
        if step == args.kill_after_step:
            ckpt.wait()
            os.kill(os.getpid(), signal.SIGKILL)

    return on_step


#: the real pair the benchmarks measure by default (in ../shared/data/3dmatch)
DEFAULT_PAIR = "7-scenes-redkitchen__0__1"


def add_pair_arg(parser: argparse.ArgumentParser) -> None:
    """``--pair NAME|PATH.npz``, the same in every benchmark."""
    parser.add_argument("--pair", default=DEFAULT_PAIR, metavar="NAME|PATH.npz",
                        help="the pair: an npz pair file, or the name of one in the --pairs folder / "
                             f"../shared/data/3dmatch (default {DEFAULT_PAIR})")


def pair_file(value: str | Path, folder: Path | None = None) -> Path:
    """``--pair`` as a file: an existing ``.npz`` path, else ``<folder>/<value>.npz`` (folder default: the shared
    3DMatch sample folder); InputError naming ``--pair`` when neither exists."""
    path = Path(value)
    if path.suffix == ".npz" or path.is_file():
        if not path.is_file():
            raise InputError(f"--pair {value}: no such file")
        return path
    if folder is None:
        root = shared_data_dir()
        if root is None or not (root / "3dmatch").is_dir():
            raise InputError(f"--pair {value}: a name needs --pairs DIR or ../shared/data/3dmatch (set "
                             "GMONET_SHARED_DATA); or give the path of an npz pair file")
        folder = root / "3dmatch"
    path = Path(folder) / f"{value}.npz"
    if not path.is_file():
        names = sorted(f.stem for f in Path(folder).glob("*.npz"))[:3]
        raise InputError(f"--pair {value!r}: not in {folder} (e.g. {', '.join(names) or 'no npz files there'})")
    return path
