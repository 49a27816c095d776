"""Shared command-line behaviour: one-line errors and a non-zero exit instead of a traceback."""
import argparse
import functools
import sys


class UserError(Exception):
    """A problem with the user's arguments or files, reported as one line."""


def run_main(main_function):
    """Wrap a tool's main(): UserError and unreadable files become one line on stderr, exit 2."""
    @functools.wraps(main_function)
    def wrapper(argv=None):
        prog = main_function.__module__.rsplit('.', 1)[-1]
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


def parser(description):
    """Make an ArgumentParser that shows the defaults in --help."""
    return argparse.ArgumentParser(
        description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
