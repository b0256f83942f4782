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
        text = " ".join(proc.stdout.split())  # argparse wraps the epilog
        assert "exit codes: 0 " in text and "2 bad input" in text and "130 interrupted" in text, sub


def test_cli_parser_builds_without_torch_and_fails_loudly():
    """The parser (and so ``cloudfit --help``) loads neither torch nor jax (nor numpy or pydantic: it
    takes 0.17 s instead of 0.7 s on the loaded test machine); an ImportError while
    building it is no longer swallowed (a fit parser without its arguments passed the old help check)."""
    code = (
        "import sys, cloudfit.cli\n"
        "p = cloudfit.cli.build_parser()\n"
        "heavy = [k for k in ('torch', 'jax', 'optimistix', 'numpy', 'pydantic') if k in sys.modules]\n"
        "fit_help = p._subparsers._group_actions[0].choices['fit'].format_help()\n"
        "gen_help = p._subparsers._group_actions[0].choices['generate'].format_help()\n"
        "print(heavy, '--solver' in fit_help, '--set' in gen_help)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[] True True"


def test_library_does_not_switch_the_matplotlib_backend(tmp_path):
    """The convergence plot draws on its own Figure: the caller's pyplot backend stays what it was."""
    code = (
        "import matplotlib\n"
        "matplotlib.use('svg')\n"
        "from cloudfit.fit.report import convergence_plot\n"
        f"convergence_plot({str(tmp_path / 'c.png')!r}, [dict(iteration=i, time_s=0.1 * i, loss=1.0 / (i + 1), "
        "stage=i // 3) for i in range(6)])\n"
        "import matplotlib.pyplot as plt\n"
        "print(matplotlib.get_backend(), len(plt.get_fignums()))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "svg 0"
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_solver_names_are_the_options_solvers():
    from cloudfit.fit.cli import CLI_SOLVERS
    from cloudfit.fit.options import SOLVERS

    assert CLI_SOLVERS == SOLVERS
