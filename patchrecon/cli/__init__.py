"""Command-line interface. Each module of this package registers its commands on ``app``.

``main()`` turns expected errors (PatchreconError, bad paths) into one red line and a non-zero exit;
``--verbose`` (anywhere on the command line) shows tracebacks and third-party logs.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

from .app import app

# Register commands: every module in this package except the plumbing.
for _mod in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    if _mod != "app":
        importlib.import_module(f"{__name__}.{_mod}")


def main(argv: list[str] | None = None) -> int:
    from ..errors import PatchreconError
    from ..log import console, setup_logging

    args = list(sys.argv[1:] if argv is None else argv)
    verbose = any(a in ("--verbose", "-v") for a in args)
    args = [a for a in args if a not in ("--verbose", "-v")]
    setup_logging(verbose)
    try:
        code = app(args=args, prog_name="patchrecon", standalone_mode=False)
    except PatchreconError as e:
        if verbose:
            console.print_exception()
        from rich.markup import escape  # (a message may hold brackets: pip install 'x[extra]')

        console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, markup=True, soft_wrap=True)
        return 1
    except KeyboardInterrupt as e:
        return _interrupted(getattr(e, "where", ""))
    except Exception as e:  # click usage errors (typer vendors click: duck-typed) and failures
        kind = type(e).__name__
        if kind == "Exit":
            return int(getattr(e, "exit_code", 0))
        if hasattr(e, "show") and hasattr(e, "exit_code"):
            e.show()
            return int(e.exit_code)
        if kind == "Abort":
            return 1
        if verbose:
            console.print_exception()
        else:
            console.print(f"[bold red]error:[/] {type(e).__name__}: {e} (rerun with --verbose for details)",
                          highlight=False, soft_wrap=True)
        return 1
    if code == 130:  # typer's exit code for a KeyboardInterrupt (it keeps the exception to itself)
        from ..errors import Interrupted

        return _interrupted(Interrupted.last)
    return 0


def _interrupted(where: str) -> int:
    """Ctrl-C: one line saying where it stopped; exit code 130 (128 + SIGINT)."""
    from ..log import console

    at = f" in {where}" if where else ""
    console.print(f"[bold red]interrupted[/]{at}: rerun the same command to continue where it stopped",
                  highlight=False, soft_wrap=True)
    return 130


if __name__ == "__main__":
    sys.exit(main())
