"""Shared command-line behaviour: one-line errors and a non-zero exit instead of a traceback."""
import argparse
import functools
import os
import pathlib
import sys


class UserError(Exception):
    """A problem with the user's arguments or files, reported as one line."""


TOOLS = ('node', 'replay', 'simulate', 'train', 'evaluate', 'export', 'intervals', 'bench', 'demo',
         'view', 'bem')


def tool_name(module=None):
    """Name the running tool (``simulate``, ``node``...) as a script, with -m, or in-process."""
    name = (module or '').rsplit('.', 1)[-1]
    if name in TOOLS:
        return name
    stem = pathlib.Path(sys.argv[0]).stem if sys.argv and sys.argv[0] else ''
    return stem if stem in TOOLS else 'roll_forecaster'


def exit_without_teardown(code):
    """
    Flush stdout and stderr, then end the process with ``code`` at once (``os._exit``).

    For a process whose work is done and whose files are closed, where the interpreter's
    teardown costs time (the node's torch and ONNX Runtime finalizers) or can abort (a torchrun
    worker's gloo threads): ``ros.process.exit_now`` and ``forecast.fleet.leave`` say why.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def run_main(main_function):
    """Wrap a tool's main(): UserError and unreadable files become one line on stderr, exit 2."""
    @functools.wraps(main_function)
    def wrapper(argv=None):
        prog = tool_name(main_function.__module__)
        try:
            return main_function(argv) or 0
        except UserError as error:
            print(f'{prog}: error: {error}', file=sys.stderr)
            return 2
        except (FileNotFoundError, PermissionError, IsADirectoryError) as error:
            print(f'{prog}: error: {error.strerror}: {error.filename}', file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            return 130
    return wrapper


class OneLineErrorParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (the reason), not usage plus reason."""

    def error(self, message):
        """Print ``prog: error: message`` and exit 2."""
        self.exit(2, f'{self.prog}: error: {message} (see --help)\n')


def parser(description, prog=None):
    """Make an ArgumentParser that shows the defaults in --help and errs in one line."""
    return OneLineErrorParser(
        prog=prog or tool_name(), description=description,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
