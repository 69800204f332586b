"""``fsitrack`` command line.

One module per command family, each registering its own sub-commands:
:mod:`.control` (daemon, start, stop, abort, status, watch, sim fault), :mod:`.runs`
(runs, show), :mod:`.export`, :mod:`.offline` (plan, reconstruct), :mod:`.simulate`, :mod:`.config_cmd`
(config check), :mod:`.devices`, :mod:`.calibrate` and :mod:`.demo`.  Exit codes are in :mod:`.common`:
0 success; 1 the command ran and failed; 2 bad usage or bad input (the message names the
file or field at fault); 3 the daemon is not running.
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    from fsitrack import __version__
    from fsitrack.cli import (
        calibrate,
        config_cmd,
        control,
        demo,
        devices,
        export,
        offline,
        runs,
        simulate,
        view,
    )

    p = argparse.ArgumentParser(prog="fsitrack", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"fsitrack {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for family in (offline, simulate, control, runs, export, config_cmd, devices, calibrate, demo, view):
        family.add_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    from fsitrack.cli.common import exit_code, say

    a = build_parser().parse_args(argv)
    try:
        return a.func(a)
    except KeyboardInterrupt:
        say(f"fsitrack {a.command}: interrupted")
        return 130
    except BrokenPipeError:  # `fsitrack runs | head`: the reader left, nothing is wrong
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as e:
        from fsitrack.errors import AccessDenied, FsitrackError

        if isinstance(e, PermissionError) and not isinstance(e, FsitrackError):  # a typed error, not a trace
            e = AccessDenied.of(e, f"fsitrack {a.command}", "stored runs are read by the service's group "
                                "(the config's [socket] group; `id` lists yours)")
        code = exit_code(e)
        if code == 1 and not _known(e):
            raise  # a bug: the traceback is worth seeing
        message = f"fsitrack {a.command}: {_message(e)}"
        say(message)
        if getattr(a, "json", False):  # a script reading stdout gets the error too
            from fsitrack.cli.common import print_json

            print_json({"error": message, "type": type(e).__name__, "exit_code": code,
                        **({"code": e.code, "data": e.data} if hasattr(e, "code") and hasattr(e, "data")
                           else {})})
        return code


def _known(e: BaseException) -> bool:
    from fsitrack.daemon.protocol import RpcError
    from fsitrack.drivers.errors import DeviceError
    from fsitrack.errors import FsitrackError

    return isinstance(e, FsitrackError | RpcError | DeviceError | OSError)


def _message(e: BaseException) -> str:
    from fsitrack.daemon.protocol import RpcError
    from fsitrack.drivers.errors import DeviceError

    if isinstance(e, RpcError):
        return f"the daemon refused: {e.message}"
    if isinstance(e, DeviceError):
        return f"{e.device}: {type(e).__name__}: {e}"
    return str(e)


if __name__ == "__main__":
    sys.exit(main())
