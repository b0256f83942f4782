"""Package boundaries: ``forward`` is torch only (never imports jax), every module imports."""

import subprocess
import sys


def test_forward_never_imports_jax():
    code = (
        "import importlib, pkgutil, sys, forward\n"
        "for m in pkgutil.iter_modules(forward.__path__):\n"
        "    importlib.import_module('forward.' + m.name)\n"
        "bad = [k for k in sys.modules if k == 'jax' or k.startswith('jax.') or k.startswith('optimistix')]\n"
        "print(len(list(pkgutil.iter_modules(forward.__path__))))\n"
        "sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert int(proc.stdout.strip()) >= 12  # the modules really were imported


def test_cli_help_is_complete():
    for sub in ("render", "sky", "model", "fit", "generate"):
        proc = subprocess.run([sys.executable, "-m", "cloudfit.cli", sub, "--help"], capture_output=True, text=True)
        assert proc.returncode == 0 and "usage: cloudfit " + sub in proc.stdout
