"""The ``cloudfit generate`` command line (``add_generate_arguments`` stays torch-free)."""

from __future__ import annotations

import sys
from pathlib import Path

from cloudfit.dataset.workers import default_workers
from cloudfit.errors import CloudfitInputError

# the dataset machinery (numpy, pydantic, torch through the sample renderer) is imported by the
# command, not by the parser: `cloudfit --help` stays fast


def add_generate_arguments(p) -> None:
    p.add_argument("--config", metavar="DATA.toml", help="dataset config (default: the embedded small-scene config; "
                   "print it with --print-config)")
    p.add_argument("-o", "--output", metavar="DATASET", help="dataset directory (created; rerun the same command to resume)")
    p.add_argument("-n", "--num-samples", type=int, default=None, help="override dataset.num_samples")
    p.add_argument("--seed", type=int, default=None, help="override dataset.seed (the global seed)")
    p.add_argument("--workers", type=int, default=None,
                   help=f"local worker processes (default: CPUs available, here {default_workers()}); 1 renders in this process")
    p.add_argument("--ray", metavar="ADDRESS", default=None, help="render on a Ray cluster: 'auto', 'ray://host:10001', "
                   "'host:6379', or 'local' to start one on this machine (pip install 'cloudfit[ray]')")
    p.add_argument("--verify", action="store_true", help="check the dataset in -o instead of generating: manifest, "
                   "every file's SHA-256, and --rerender random samples bit for bit")
    p.add_argument("--rerender", type=int, default=2, metavar="K", help="with --verify: samples to re-render (default 2)")
    p.add_argument("--allow-code-change", action="store_true", help="resume a dataset made by other code")
    p.add_argument("--print-config", action="store_true", help="print the embedded default config and exit; with --config "
                   "or --set, that config with every default filled in")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a config key, value in TOML syntax (repeatable), e.g. --set medium.g='[0.8, 0.9]'")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def generate_command(args) -> int:
    from cloudfit.dataset.config import DEFAULT_CONFIG_TOML, load_config
    from cloudfit.dataset.generation import generate
    from cloudfit.dataset.runners import DatasetError
    from cloudfit.dataset.store import verify

    if args.print_config:
        if args.config or args.set:
            print(tomllib_dumps(load_config(args.config, sets=args.set).to_dict()), end="")
        else:
            print(DEFAULT_CONFIG_TOML, end="")
        return 0
    if not args.output:
        raise CloudfitInputError("no dataset directory", key="-o", expected="-o DATASET", got=None)
    if args.rerender < 0:
        raise CloudfitInputError("invalid value", key="--rerender", expected="K >= 0 samples to re-render", got=args.rerender)
    if args.verify:
        rep = verify(args.output, rerender=args.rerender)
        for note in rep.notes:
            print(f"NOTE {note}")
        for prob in rep.problems:
            print(f"FAIL {prob}")
        status = "OK" if rep.ok else f"{len(rep.problems)} problem(s)"
        rr = f", re-rendered {len(rep.rerendered)} bit-exact" if rep.ok and rep.rerendered else ""
        print(f"verified {rep.samples} samples, {rep.files} files{rr}: {status}")
        return 0 if rep.ok else 1
    from cloudfit.imageio import check_writable

    check_writable(Path(args.output) / "dataset.json", "dataset directory")
    overrides = {}
    if args.num_samples is not None:
        overrides["dataset.num_samples"] = args.num_samples
    if args.seed is not None:
        overrides["dataset.seed"] = args.seed
    cfg = load_config(args.config, overrides, sets=args.set)
    try:
        rep = generate(cfg, args.output, workers=args.workers, ray_address=args.ray, progress=not args.quiet,
                       allow_code_change=args.allow_code_change)
    except DatasetError as exc:
        print(f"cloudfit: error: {exc}; rerun the same command to resume", file=sys.stderr)
        return 1
    print(f"dataset {rep.out_dir}: {rep.num_samples} samples ({rep.rendered} rendered now, {rep.already_done} already there)")
    return 0


def tomllib_dumps(d: dict) -> str:
    import tomli_w

    return tomli_w.dumps(d)
