"""The ``ihn`` command line: a thin layer over the library.

Start-up stays cheap: this module imports only click and the package's version, and each
command's module (which may import torch, cv2 or the api) is imported only when that command
runs. ``ihn --help`` lists every command from :data:`COMMANDS` without importing any of them.

Adding a command is one line in :data:`COMMANDS` plus its module ``ihn_cli/cli/<name>.py``.
"""

from __future__ import annotations

from ._early import catch_early_ctrl_c, guard_closed_stdout, set_sigint

# Ctrl-C while the modules below load: one line and 130, not a traceback from inside an import
# (restored at the end of this module, so that a program importing the CLI keeps its own handler).
_sigint_before_import = catch_early_ctrl_c()

import importlib  # noqa: E402
import logging  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402

import click  # noqa: E402

from .. import __version__  # noqa: E402
from ._errors import error_edge, one_line_usage, stdout_error  # noqa: E402

__all__ = ["main", "run", "COMMANDS"]

# Commands after which :func:`run` may skip the interpreter's teardown (see there). Not `train`:
# it may have worker processes and threads to wind down, and a run of hours gains nothing.
QUICK_EXIT = frozenset({"align", "warp", "models", "bench", "compare", "stitch", "stabilize"})
_quick_exit = False
# The extra a command needs beyond the light install (the others need torch only for --engine torch,
# --weights FILE.pt or --random-init, which say so themselves).
COMMAND_EXTRAS = {"train": "train", "export": "train"}
_command_name = None  # not `_command`: the submodule cli._command would replace it on import

# name -> ("module:function", short help shown by `ihn --help`). The function is a click.Command.
COMMANDS: dict[str, tuple[str, str]] = {
    "align": ("ihn_cli.cli.align:align", "Estimate the homography that aligns SRC to TGT."),
    "warp": ("ihn_cli.cli.warp:warp", "Warp an image with a homography (e.g. align's JSON)."),
    "models": ("ihn_cli.cli.models:models", "List the known models and whether they are trained."),
    "train": ("ihn_cli.cli.train:train", "Train IHN on a folder of images (synthetic homographies)."),
    "bench": ("ihn_cli.cli.bench:bench", "Measure IHN's speed here, next to SIFT+RANSAC on the same pairs."),
    "compare": ("ihn_cli.cli.compare:compare", "Compare IHN and SIFT/ORB/MAGSAC baselines: corner errors, plot."),
    "export": ("ihn_cli.cli.export:export", "Export a model as one ONNX graph (for the onnx engine)."),
    "stitch": ("ihn_cli.cli.stitch:stitch", "Stitch overlapping images of a planar scene into one mosaic."),
    "stabilize": ("ihn_cli.cli.stabilize:stabilize", "Stabilise a shaky video: smooth the camera path, crop."),
}


class LazyGroup(click.Group):
    """A group whose commands are imported by name from :data:`COMMANDS` only when invoked.

    Every command invocation runs inside :func:`error_edge`, so library errors become one line
    ``Error: ...`` and their exit code, whatever the command.
    """

    def list_commands(self, ctx):
        return sorted(set(COMMANDS) | set(super().list_commands(ctx)))

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return super().get_command(ctx, name)
        global _quick_exit, _command_name
        _quick_exit, _command_name = name in QUICK_EXIT, name
        target, _ = COMMANDS[name]
        module_name, attr = target.split(":")
        from ..runtime import keep_freed_memory, single_threaded_numpy_blas

        single_threaded_numpy_blas()  # before any command imports numpy
        if name in ("align", "bench", "compare", "train"):
            keep_freed_memory()  # the network's big buffers are reused instead of page-faulted in again
        return getattr(importlib.import_module(module_name), attr)

    def format_commands(self, ctx, formatter):
        # Short help from the registry, so that `ihn --help` imports no command module.
        rows = []
        for name in self.list_commands(ctx):
            if name in COMMANDS:
                rows.append((name, COMMANDS[name][1]))
            else:
                cmd = super().get_command(ctx, name)
                rows.append((name, cmd.get_short_help_str(formatter.width)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)

    def parse_args(self, ctx, args):
        try:
            return super().parse_args(ctx, args)
        except click.UsageError as e:  # `ihn --bogus`: one line, as inside the commands
            raise one_line_usage(e) from None
        except OSError as e:  # `ihn --help > /dev/full`
            raise stdout_error(e) from None

    def invoke(self, ctx):
        with error_edge():
            try:
                return super().invoke(ctx)
            except ModuleNotFoundError as e:  # an optional package: one line naming its extra, exit 6
                from ..host import missing_module

                error = missing_module(e, f"ihn {_command_name}", COMMAND_EXTRAS.get(_command_name))
                if error is None:
                    raise
                raise error from None


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "-V", "--version", prog_name="ihn", message="%(prog)s %(version)s")
def main():
    """Align two images by estimating the homography between them with IHN,
    the Iterative Homography Network (Cao et al., CVPR 2022).

    \b
      ihn align src.jpg tgt.jpg -o warped.png      homography as JSON on stdout
      ihn warp src.jpg --matrix result.json -o w.png
      ihn models                                   the models and their status

    Set IHN_DEBUG=1 to see a traceback for unexpected errors.
    """


def run() -> None:
    """The console entry point: :func:`main`, then, once its output is flushed, ``os._exit``.

    The interpreter's teardown (freeing every module; torch's, onnxruntime's and OpenCV's own exit
    work) is a measurable part of a short ``ihn align`` on either engine (docs/benchmarks.md); none
    of it matters to a process whose outputs are all written (atomically, and closed) by then.
    Only after the commands in :data:`QUICK_EXIT`, and never with ``IHN_NO_QUICK_EXIT=1``
    (profilers and coverage tools need their atexit hooks).
    """
    catch_early_ctrl_c()  # until the error edge takes over, and again after it
    guard_closed_stdout()
    try:
        main()  # standalone mode: always ends in SystemExit
        code = 0
    except SystemExit as e:
        code = e.code
    if not _quick_exit or os.environ.get("IHN_NO_QUICK_EXIT") == "1":
        sys.exit(code)
    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message") prints it and exits 1
        print(code, file=sys.stderr)
        code = 1
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):  # a closed pipe (`| head`) or stream: nothing left to say
            pass
    os._exit(code)


set_sigint(_sigint_before_import)
