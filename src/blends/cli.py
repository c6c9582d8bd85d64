"""The ``blends`` command line: a thin layer over the library.

Each command parses its options, calls one library function and reports; errors the user
can fix (bad files, bad options) are printed as one clear message with exit code 2.
"""

from __future__ import annotations

import sys

import click

from blends import __version__


class UserError(click.ClickException):
    exit_code = 2


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="blends")
def cli() -> None:
    """BLENDS: post-processing INS/GNSS navigation with EKF, TFS, RTSS and learned smoothing."""


def main() -> None:
    try:
        cli(standalone_mode=True)
    except KeyboardInterrupt:
        sys.exit(130)
