"""The command line around the Hydra jobs: checks before any work, and errors as one line.

``scripts/run.py`` and ``scripts/pretrain.py`` call :func:`main`: it checks the configuration of
every job the command line asks for — every point of a sweep — before Hydra starts the first one
(composition, every range, the plant's references, the device, the checkpoint to warm-start or
resume from, the output directory), prints ``error: <what is wrong>`` and exits with status 2 when
something is off, with no traceback (``--debug`` or ``HYDRA_FULL_ERROR=1`` shows it), and only
then hands the command line to Hydra.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

from ..config import ConfigError

USER_ERRORS: tuple[type[BaseException], ...] = (
    ConfigError,
    FileNotFoundError,
    PermissionError,
    NotADirectoryError,
)
"""Errors of the user's input, shown as one ``error:`` line; anything else is a bug and keeps its traceback."""

_HYDRA_FLAGS = {"-m", "--multirun"}
_PASS_THROUGH = (
    "--help",
    "-h",
    "--hydra-help",
    "--cfg",
    "-c",
    "--info",
    "-i",
    "--shell-completion",
    "-sc",
    "--version",
)


class Interrupted(Exception):
    """A run stopped by SIGINT/SIGTERM after saving its state (the message says how to resume),
    or one the signal reached after its last step, whose results are complete."""


class SweepInterrupted(KeyboardInterrupt):
    """A sweep job stopped by SIGINT/SIGTERM: the sweep stops too. A ``KeyboardInterrupt``, so that
    Hydra's launcher, which catches every ``Exception`` of a job to run the next one, lets it
    through to :func:`main`."""


def debug_requested(argv: list[str]) -> bool:
    return "--debug" in argv or os.environ.get("HYDRA_FULL_ERROR") == "1"


def describe(err: BaseException) -> str:
    """One readable line (or a few) for a user error, including Hydra's composition errors."""
    from hydra.errors import ConfigCompositionException, HydraException

    if isinstance(err, ConfigCompositionException | HydraException):
        text = f"{err}\n{err.__cause__ or ''}"
        key = re.search(r"full_key: ([\w.\[\]]+)", text)
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        if key and ("not in struct" in text or re.search(r"Key '.*' not in '\w+'", text)):
            if "'FaultConfig'" in text:  # an entry of the faults list: OmegaConf names the key alone
                from dataclasses import fields

                from .schema import FaultConfig

                known = ", ".join(f.name for f in fields(FaultConfig))
                return f"faults: {key.group(1)}: unknown key of a fault (a fault has {known})"
            return (
                f"{key.group(1)}: unknown key (no such setting; see docs/configuration.md or "
                "`python scripts/run.py --cfg job` for every key)"
            )
        if key:
            cause = str(err.__cause__ or err).splitlines()[0]
            return f"{key.group(1)}: {cause}"
        return first
    return str(err)


def job_overrides(argv: list[str]) -> tuple[bool, list[list[str]], list[str]] | None:
    """``(multirun, jobs, hydra_overrides)`` for a command line, or None when it is not a plain
    (multi)run (``--help``, ``--cfg``, an unknown flag: left to Hydra). ``jobs`` holds each job's
    own overrides (a sweep expanded as Hydra's basic sweeper does)."""
    if any(a in _PASS_THROUGH or a.startswith("--cfg") for a in argv):
        return None
    multirun = any(a in _HYDRA_FLAGS for a in argv)
    args = [a for a in argv if a not in _HYDRA_FLAGS and a != "--debug"]
    if any(a.startswith("-") for a in args):
        return None
    hydra_ov = [a for a in args if a.startswith(("hydra.", "hydra/", "+hydra.", "++hydra."))]
    task = [a for a in args if a not in hydra_ov]
    if not multirun:
        return False, [task], hydra_ov
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(task)
    batches = BasicSweeper.split_arguments(parsed, None)
    return True, [list(job) for batch in batches for job in batch], hydra_ov


def _searchpath(hydra_ov: list[str]) -> list[str]:
    return [o for o in hydra_ov if o.startswith("hydra.searchpath")]


def _run_dir(hydra_ov: list[str], multirun: bool) -> Path:
    """The directory the job(s) will write into (before Hydra's ``${now:…}`` is resolved)."""
    key = "hydra.sweep.dir=" if multirun else "hydra.run.dir="
    for o in hydra_ov:
        if o.startswith(key):
            return Path(o[len(key) :])
    return Path("outputs") / ("multirun" if multirun else "runs")


def check_output_dir(path: Path, key: str) -> None:
    """The nearest existing ancestor of ``path`` must be a writable directory (nothing on the way a file)."""
    p = path
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    if p.exists() and not p.is_dir():
        raise ConfigError(
            f"{key}: {path} is not writable ({p} is a file); choose another directory with {key}=…"
        )
    if p.exists() and not os.access(p, os.W_OK | os.X_OK):
        raise ConfigError(
            f"{key}: {path} is not writable (no permission in {p}); choose another with {key}=…"
        )


def _job_dir(hydra_ov: list[str], multirun: bool) -> Path | None:
    """A single run's own directory when the command line names it (``hydra.run.dir=`` without
    interpolation), else None: the default's ``${now:…}`` and a sweep's job directories are new."""
    if multirun or not any(o.startswith("hydra.run.dir=") for o in hydra_ov):
        return None
    path = _run_dir(hydra_ov, multirun)
    return None if "${" in str(path) else path


def preflight(argv: list[str], config_name: str, check: Callable[[dict, Path | None], None]) -> int:
    """Compose and ``check`` every job of the command line; raise the first user error, naming
    the sweep point. ``check(cfg, job_dir)`` gets a single run's directory when the command line
    names it (None otherwise), so that what the job would refuse there is refused before Hydra
    writes into it. Returns the number of jobs checked (0 when the line is left to Hydra)."""
    from .compose import compose_config

    plan = job_overrides(argv)
    if plan is None:
        return 0
    multirun, jobs, hydra_ov = plan
    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    check_output_dir(_run_dir(hydra_ov, multirun), key)
    extra = _searchpath(hydra_ov)
    job_dir = _job_dir(hydra_ov, multirun)
    for i, job in enumerate(jobs):
        try:
            cfg = compose_config([*job, *extra], config_name=config_name)
            check(cfg, job_dir)
        except Exception as err:  # noqa: BLE001 - re-raised as a user error naming the job, or as is
            from hydra.errors import HydraException

            if not isinstance(err, USER_ERRORS + (HydraException,)):
                raise
            where = f"sweep point {i} ({' '.join(job)}): " if multirun and len(jobs) > 1 else ""
            raise ConfigError(where + describe(err)) from err
    return len(jobs)


def main(
    hydra_main: Callable[[], object], config_name: str, check: Callable[[dict, Path | None], None]
) -> None:
    """Preflight, then Hydra; user errors as ``error: …`` with exit status 2, an interrupted run
    with status 130 after its resume hint."""
    argv = sys.argv[1:]
    debug = debug_requested(argv)
    if debug:
        os.environ["HYDRA_FULL_ERROR"] = "1"  # the jobs' own errors with their traceback too
    if "--debug" in sys.argv:
        sys.argv.remove("--debug")
    resume = [a.split("=", 1)[1] for a in argv if a.startswith("resume=")]
    run_dirs = [a.split("=", 1)[1] for a in argv if a.startswith("hydra.run.dir=")]
    single_resume = bool(resume) and not any(a in _HYDRA_FLAGS for a in argv)
    if single_resume and not run_dirs:
        # a resumed run continues in its own directory; Hydra writes no second .hydra/ there
        sys.argv += [f"hydra.run.dir={resume[0]}", "hydra.output_subdir=null"]
    try:
        preflight(argv, config_name, check)
        if single_resume and run_dirs:
            raise ConfigError(
                f"hydra.run.dir: a resumed run continues in its own directory ({resume[0]}); "
                "leave hydra.run.dir out"
            )
        hydra_main()
        from .sweep import LAST_SWEEP

        if LAST_SWEEP.get("failed"):  # set by the summary callback: some job of the sweep failed
            print(
                f"error: {LAST_SWEEP['failed']} of {LAST_SWEEP['jobs']} jobs failed: {LAST_SWEEP['summary']}",
                file=sys.stderr,
            )
            sys.exit(1)
    except Interrupted as err:
        print(str(err), file=sys.stderr)
        sys.exit(130)
    except SweepInterrupted:  # the job printed its resume command, the summary is written
        print("error: the sweep was interrupted; the jobs not started did not run", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:  # a second Ctrl-C (at once), or a launcher's worker pool
        if debug:
            raise
        hint = ""
        if config_name == "config":
            hint = "; a run's checkpoint.pt, where it has one, resumes it (python scripts/run.py resume=<run dir>)"
        print(f"error: interrupted at once{hint}", file=sys.stderr)
        sys.exit(130)
    except USER_ERRORS as err:
        if debug:
            raise
        print(f"error: {describe(err)}", file=sys.stderr)
        sys.exit(2)


def check_run(cfg: dict, job_dir: Path | None = None) -> None:
    """Everything :func:`rknn_torch.app.runner.run` checks before its first step, for one job
    (writing into ``job_dir``, when known)."""
    from .runner import check_before_run, check_own_sources

    check_before_run(cfg)
    if job_dir is not None and not cfg.get("resume"):  # a resumed run's config is its checkpoint's
        check_own_sources(cfg, job_dir)


def check_pretrain(cfg: dict, job_dir: Path | None = None) -> None:
    """Everything :func:`rknn_torch.app.pretrain.pretrain` checks before any work (writing into
    ``job_dir``, when known)."""
    from .pretrain import check_own_source, validate_pretrain

    validate_pretrain(cfg)
    if job_dir is not None:
        check_own_source(cfg, job_dir)


class record_failure:  # noqa: N801 - a context manager used like a function
    """Inside a Hydra job: a run that fails leaves its error in its directory (``error.txt``, the
    traceback too for anything but a user error), so no failed run is an empty directory and a
    sweep's summary has a row for it. A single run then ends the process: ``error: …`` with status
    2 for a user error, the resume hint with status 130 for an interrupted run (Hydra would
    otherwise print a traceback). In a sweep the error is printed as ``error: job <dir>: …`` and
    swallowed (``failed`` is set; the job function returns without a result), so the other jobs
    run, the sweep's summary gets a row for this one, and :func:`main` ends with status 1; an
    interrupted job prints its resume command, writes the summary so far and stops the sweep
    (:class:`SweepInterrupted`, status 130)."""

    def __init__(self, out_dir, single: bool | None = None) -> None:
        self.out_dir = Path(out_dir)
        self.failed = False
        if single is None:
            from hydra.core.hydra_config import HydraConfig
            from hydra.types import RunMode

            single = HydraConfig.get().mode == RunMode.RUN
        self.single = single

    def __enter__(self) -> record_failure:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is None:
            return False
        if isinstance(exc, Interrupted):
            print(str(exc), file=sys.stderr)
            if self.single:
                sys.exit(130)
            from .sweep import write_summary

            write_summary(self.out_dir.parent)  # the jobs so far, this one as interrupted
            raise SweepInterrupted(str(exc)) from exc
        if isinstance(exc, KeyboardInterrupt):
            return False
        import traceback

        self.out_dir.mkdir(parents=True, exist_ok=True)
        text = f"error: {describe(exc)}\n"
        if not isinstance(exc, USER_ERRORS):
            text += "".join(traceback.format_exception(exc_type, exc, tb))
        (self.out_dir / "error.txt").write_text(text)
        with (self.out_dir / "run.log").open("a") as fh:
            fh.write(text)
        if self.single:
            if isinstance(exc, USER_ERRORS) and not debug_requested(sys.argv):
                print(f"error: {describe(exc)}", file=sys.stderr)
                sys.exit(2)
            return False
        if debug_requested(sys.argv):
            return False
        print(f"error: job {self.out_dir}: {describe(exc)}", file=sys.stderr)
        self.failed = True
        return True


def run_script(fn: Callable[[], object]) -> None:
    """Run an argparse script's ``main`` with the same user-error handling as :func:`main`:
    ``error: …`` and exit status 2 (``--debug`` or HYDRA_FULL_ERROR=1 for the traceback), Hydra's
    composition errors (an unknown key or config group option in the overrides) included."""
    from hydra.errors import HydraException

    debug = debug_requested(sys.argv)
    if "--debug" in sys.argv:
        sys.argv.remove("--debug")
    try:
        fn()
    except (*USER_ERRORS, HydraException) as err:
        if debug:
            raise
        print(f"error: {describe(err)}", file=sys.stderr)
        sys.exit(2)


def positive_int(text: str) -> int:
    """An argparse ``type``: an integer ≥ 1 (a count of threads, environments, steps)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer ≥ 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


def check_out(out: Path | None, inputs: Iterable[str | Path] = (), key: str = "--out") -> None:
    """Before any work: a script's Markdown output ``out`` can be written — not a directory, no
    file on the way to it, permission to write — and is none of its ``inputs`` (files it reads,
    which the Markdown would overwrite). An existing file is rewritten, as documented commands do.
    :class:`ConfigError` otherwise, naming ``key``."""
    if out is None:
        return
    from ..checkpoint import check_output_file

    check_output_file(out, key, example="result.md")  # not a directory, no file on the way
    if out.exists():
        for path in inputs:
            if Path(path).exists() and os.path.samefile(out, path):
                raise ConfigError(f"{key}: {out} is the input {path}, which the Markdown would overwrite")
        if not os.access(out, os.W_OK):
            raise ConfigError(f"{key}: {out} is not writable (no permission)")
        return
    p = next(a for a in out.parents if a.exists())  # a directory: check_output_file saw to that
    if not os.access(p, os.W_OK | os.X_OK):
        raise ConfigError(f"{key}: {out} cannot be written (no permission in {p})")


def emit_markdown(md: str, out: Path | None) -> None:
    """A script's Markdown result: printed, and written to ``out`` (parents made) when given."""
    print(md)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(md + "\n", encoding="utf-8")
