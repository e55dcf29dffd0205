"""A console script's main() run in this process, answering as ``subprocess.run`` would.

The bad-input tests run a CLI dozens of times to see a one-line error and
exit 2; a fresh interpreter per case spends ~6 s importing torch and scipy
before argparse even looks at the flags. ``run_main`` calls the module's
``main(argv)`` here instead, with its stdout and stderr captured, and returns
the same ``CompletedProcess``: the exit code (``SystemExit``'s, or main's
return value), and, where the CLI let an exception escape, its traceback on
stderr and exit 1, as the interpreter would print it. The working directory,
environment and torch's thread count are restored afterwards. Each console
script still runs as a real process in the tests that start it
(``test_all_three_console_scripts_answer`` and the end-to-end tests).
"""
from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import os
import subprocess
import sys
import traceback
from pathlib import Path


def _load(module: str):
    if not module.endswith(".py"):
        return importlib.import_module(module)
    name = Path(module).stem
    if name not in sys.modules:          # the scripts import each other by name (scripts/ on sys.path)
        spec = importlib.util.spec_from_file_location(name, module)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def run_main(module: str, *args: str, cwd=None, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python -m module *args`` run in this process (``module.main(argv)``); a path ending in ``.py``
    is a script, ``python path *args``."""
    import torch

    main = _load(module).main
    out, err = io.StringIO(), io.StringIO()
    here, saved_env, threads = os.getcwd(), dict(os.environ), torch.get_num_threads()
    try:
        if cwd is not None:
            os.chdir(cwd)
        os.environ.update(env or {})
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:
                code = exc.code
                if isinstance(code, str):
                    print(code, file=err)
                    code = 1
            except Exception:                      # what the interpreter would print and exit 1 with
                traceback.print_exc(file=err)
                code = 1
    finally:
        os.chdir(here)
        os.environ.clear()
        os.environ.update(saved_env)
        torch.set_num_threads(threads)
    return subprocess.CompletedProcess([module, *args], 0 if code is None else int(code), out.getvalue(),
                                       err.getvalue())
