"""The console of actvla's entry points: progress bars and summary lines there, library noise in a log file.

An entry point (the `actvla` CLI, `python -m flows.pipeline`) runs its command inside `console(workspace,
command, verbose)`. Until it ends:

- every log record at INFO and above, and every Python warning (`logging.captureWarnings`), goes to
  `<workspace>/logs/<command>.log` (appended to, one header line per run; created at the first record, so a
  command that logs nothing leaves no file);
- the console shows warnings and errors, a Prefect run's summary lines (`<stage>: <text>`, see `SUMMARY`),
  the stages' tqdm bars and what the command prints. Library chatter stays in the file: Prefect's engine
  lines ("Beginning flow run", "Finished in state Completed()"), FFmpeg's encoder statistics (libx264, routed
  through PyAV's logging by `actvla.evaluation.videos`), LIBERO's "[info] Applying task order" prints
  (`route_prints`), LeRobot's model-loading prints and the warnings it logs on the root logger ("Vision
  embedding key might need handling"), transformers' deprecation notices, Python warnings of libraries
  (py.warnings), Hugging Face datasets' "Map" bars;
- `verbose` shows all of it on the console too.

Worker processes (`actvla.process_pool`) read the log file and verbosity from the environment
(`from_environment`), so their records reach the same file.
"""
from __future__ import annotations

import builtins
import io
import logging
import os
import re
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Iterator

LOG_FILE_ENV = "ACTVLA_LOG_FILE"
VERBOSE_ENV = "ACTVLA_VERBOSE"
LOGS_DIR = "logs"

# A stage's summary line as a Prefect flow or task logs it: "compose: 32 valid ...", "synthesize: 0 accepted ...".
SUMMARY = re.compile(r"^(originals|compose|train|retrain|evaluate|latents|synthesize|iterate|audit)\b[^:\n]{0,60}: ")
PREFECT_RUN_LOGGERS = ("prefect.flow_runs", "prefect.task_runs")
# loggers that are noise below this level whatever their level (FFmpeg's warnings are mostly about formats)
NOISY_BELOW = {"py.warnings": logging.CRITICAL + 1, "libav": logging.ERROR, "ffmpeg": logging.ERROR,
               "transformers": logging.ERROR}  # transformers: deprecation notices of the code LeRobot calls
# source directories whose records on the root logger are noise below this level (LeRobot's modeling code calls
# logging.warning about every checkpoint it loads)
NOISY_SOURCES_BELOW = {f"{os.sep}lerobot{os.sep}": logging.ERROR}
# loggers whose INFO floods even the log file (Prefect's HTTP client: a line per API call)
FILE_LEVELS = {"httpx": logging.WARNING, "httpcore": logging.WARNING}

_state: dict = {"active": False}


def log_path(workspace: Path, command: str) -> Path:
    return Path(workspace) / LOGS_DIR / f"{command}.log"


def progress_bars() -> bool:
    """Whether a stage should draw its tqdm bar: inside an entry point's `console` (the CLI, the pipeline
    without a server), not in a Prefect worker's task or a library call that chose none."""
    return bool(_state["active"])


class ConsoleFilter(logging.Filter):
    """What an entry point's console shows of the log records (the file gets them all)."""

    def __init__(self, verbose: bool):
        super().__init__()
        self.verbose = verbose
        self.diverted = 0
        self._last: logging.LogRecord | None = None

    def filter(self, record: logging.LogRecord) -> bool:
        if self.verbose or _shown(record):
            return True
        if record is not self._last:  # several console handlers see one record in turn: count it once
            self.diverted += 1
            self._last = record
        return False


def _shown(record: logging.LogRecord) -> bool:
    for name, level in NOISY_BELOW.items():
        if record.name == name or record.name.startswith(name + "."):
            return record.levelno >= level
    if record.name == "root":
        for source, level in NOISY_SOURCES_BELOW.items():
            if source in (record.pathname or ""):
                return record.levelno >= level
    if record.levelno >= logging.WARNING:
        return True
    if record.name.startswith(PREFECT_RUN_LOGGERS) and record.levelno >= logging.INFO:
        try:
            return bool(SUMMARY.match(record.getMessage()))
        except Exception:  # a malformed record: the handler reports it
            return True
    return False


class _Console(logging.StreamHandler):
    """stderr through tqdm.write, so that a record does not land in the middle of a progress bar."""

    def __init__(self):
        super().__init__(sys.stderr)

    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        return text if record.levelno < logging.WARNING else f"{record.levelname.lower()}: {text}"

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=self.stream)
        except Exception:
            self.handleError(record)


class LogFile(logging.FileHandler):
    """Appends to `path`, opened (directory and a header line) at the first record."""

    def __init__(self, path: Path, header: str):
        self.header = header
        super().__init__(path, mode="a", encoding="utf-8", delay=True)
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))

    def _open(self):
        Path(self.baseFilename).parent.mkdir(parents=True, exist_ok=True)
        stream = super()._open()
        if self.header:
            stream.write(self.header + "\n")
        return stream


def _stream_handlers(root: logging.Logger) -> tuple[list[logging.Handler], bool]:
    """(the root's handlers that write to a stream rather than a file — Prefect's console handler, a basicConfig
    one —, whether one of them writes to this process's terminal now). All of them get the console's view: a
    handler made before sys.stderr was redirected (Prefect sets its logging up once, at import) holds the
    earlier stream and is a console all the same."""
    terminals = {id(s) for s in (sys.stderr, sys.stdout, sys.__stderr__, sys.__stdout__)}
    streams = [h for h in root.handlers if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler)]
    return streams, any(id(getattr(h, "stream", None)) in terminals for h in streams)


@contextmanager
def console(workspace: Path, command: str, verbose: bool = False) -> Iterator[ConsoleFilter]:
    """Run an entry point's command with the console described above; yields the filter (its `diverted`
    counts the records kept off the console). Everything is undone on exit; `ACTVLA_VERBOSE=1` in the
    environment is `verbose` too. After a command that kept records off the console, one line says where."""
    verbose = verbose or os.environ.get(VERBOSE_ENV) == "1"
    path = log_path(workspace, command).resolve()
    root = logging.getLogger()
    header = f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join([Path(sys.argv[0]).name, *sys.argv[1:]])}"
    file_handler = LogFile(path, header)
    keep = ConsoleFilter(verbose)
    terminals, on_terminal = _stream_handlers(root)
    own = None
    if not on_terminal:
        own = _Console()
        terminals = [*terminals, own]
        root.addHandler(own)
    for h in terminals:
        h.addFilter(keep)
    root.addHandler(file_handler)
    saved_levels = {name: logging.getLogger(name).level for name in ("", *FILE_LEVELS)}
    root.setLevel(min(root.level or logging.WARNING, logging.INFO))
    for name, level in FILE_LEVELS.items():
        logging.getLogger(name).setLevel(max(logging.getLogger(name).level, level))
    saved_env = {k: os.environ.get(k) for k in (LOG_FILE_ENV, VERBOSE_ENV)}
    os.environ[LOG_FILE_ENV] = str(path)
    os.environ[VERBOSE_ENV] = "1" if verbose else "0"
    logging.captureWarnings(True)
    bars = quiet_datasets() if "datasets" in sys.modules else None
    was_active, _state["active"] = _state["active"], True
    finished = False
    try:
        yield keep
        finished = True
    finally:
        _state["active"] = was_active
        if bars is not None:
            _datasets_bars(bars)
        logging.captureWarnings(False)
        for k, v in saved_env.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
        for name, level in saved_levels.items():
            logging.getLogger(name).setLevel(level)
        root.removeHandler(file_handler)
        file_handler.close()
        for h in terminals:
            h.removeFilter(keep)
        if own is not None:
            root.removeHandler(own)
        if finished and keep.diverted and path.exists():
            print(f"({keep.diverted} library log lines in {path}; --verbose shows them here)", file=sys.stderr)


def from_environment() -> None:
    """In a worker process of an entry point (a spawned pool's, a Prefect process runner's): its records go
    to the entry point's log file, and to the console only as the entry point's console would show them.
    Once per process; a no-op outside an entry point."""
    path = os.environ.get(LOG_FILE_ENV)
    if not path or _state["active"] or _state.get("worker") == path:  # not configured, the entry point, done
        return
    _state["worker"] = path
    keep = ConsoleFilter(os.environ.get(VERBOSE_ENV) == "1")
    root = logging.getLogger()
    terminals, on_terminal = _stream_handlers(root)  # Prefect's, in a task runner's process
    if not on_terminal:
        terminals.append(_Console())
        root.addHandler(terminals[-1])
    for h in terminals:
        h.addFilter(keep)
    root.addHandler(LogFile(Path(path), ""))
    root.setLevel(min(root.level or logging.WARNING, logging.INFO))
    for name, level in FILE_LEVELS.items():
        logging.getLogger(name).setLevel(max(logging.getLogger(name).level, level))
    logging.captureWarnings(True)


def quiet_datasets() -> bool:
    """Hugging Face datasets draws a "Map" bar per recorded episode (lerobot's `embed_images`): off unless an
    entry point is verbose. Called where datasets is loaded anyway (the recording writer); returns the previous
    state."""
    from datasets.utils import logging as hf_logging

    previous = hf_logging.is_progress_bar_enabled()
    _datasets_bars(os.environ.get(VERBOSE_ENV) == "1")
    return previous


def _datasets_bars(enabled: bool) -> None:
    from datasets.utils import logging as hf_logging

    (hf_logging.enable_progress_bar if enabled else hf_logging.disable_progress_bar)()


def route_prints(module: ModuleType, logger: str) -> ModuleType:
    """Make `module`'s own print() calls log records of `logger`: "[warning] ..." and "[error] ..." at those
    levels, the rest at INFO. A print to another file than stdout stays a print. Returns the module."""
    if getattr(getattr(module, "print", None), "routed_to", None) == logger:
        return module
    log = logging.getLogger(logger)

    def _print(*args, sep=" ", end="\n", file=None, flush=False):
        if file is not None and file is not sys.stdout:
            builtins.print(*args, sep=sep, end=end, file=file, flush=flush)
            return
        buffer = io.StringIO()
        builtins.print(*args, sep=sep, end="", file=buffer)
        text = buffer.getvalue()
        lowered = text.lstrip().lower()
        level = (logging.ERROR if lowered.startswith("[error]")
                 else logging.WARNING if lowered.startswith("[warning]") else logging.INFO)
        log.log(level, "%s", text)

    _print.routed_to = logger
    module.print = _print
    return module
