"""Many fits at once: ``cloudfit fit --batch FOLDER_OR_LIST -o OUT [--workers N | --ray ADDRESS]``.

Targets: every image (``.exr``, ``.png``, ``.jpg``, ``.jpeg``, ``.tif``, ``.tiff``) in a folder (an
EXR's same-name PNG, the preview ``cloudfit render`` writes, is skipped), or
the paths listed in a text file (one per line; ``#`` comments). A target ``NAME.ext`` uses the scene
``NAME.toml`` and the mask ``NAME.mask.png`` beside it when they exist (a render target needs its
scene). Each fit writes into ``OUT/NAME/`` (the single-fit outputs) and checkpoints there, so a
killed batch started again skips the finished targets (their ``report.json``) and resumes the
others from their checkpoints. At the end ``OUT/summary.csv`` and ``OUT/summary.json`` list one row
per target (status, metrics, g / albedo / optical thickness with sigmas, time), written atomically.

Runners: in-process one after the other (default), ``--workers N`` local processes (the standard
library's process pool, one torch thread each), or ``--ray ADDRESS`` tasks on a Ray cluster
(``auto`` for a running local one; Ray is optional: ``pip install ray``); every runner calls the
same ``fit_target`` so the results do not depend on the runner.
"""

from __future__ import annotations

import csv
import io
import json
import logging
from pathlib import Path

from cloudfit.errors import CloudfitInputError

_log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".exr", ".png", ".jpg", ".jpeg", ".tif", ".tiff")
SUMMARY_FIELDS = ("name", "target", "status", "exit_code", "message", "time_s", "balls", "image_rel_rmse",
                  "cloud_rel_rmse", "ssim", "g", "g_sigma", "g_statement", "albedo", "albedo_sigma",
                  "optical_thickness", "optical_thickness_sigma", "error")


def list_targets(source: str | Path) -> list[dict]:
    """[{name, target, scene, mask}] of a folder or a list file (names unique, sorted by name)."""
    src = Path(source)
    if src.is_dir():
        paths = sorted(p for p in src.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                       and not p.name.lower().endswith(".mask.png"))
    elif src.is_file():
        try:
            lines = src.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError:
            raise CloudfitInputError("not a UTF-8 text list of targets", file=str(src),
                                     fix="pass a folder of images or a text file with one image path per line") from None
        paths = []
        for i, line in enumerate(lines, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            p = Path(line) if Path(line).is_absolute() else src.parent / line
            if not p.is_file():
                raise CloudfitInputError("target not found", file=f"{src}:{i}", expected="an existing image", got=line)
            paths.append(p)
    else:
        raise CloudfitInputError("batch source not found", key="--batch", expected="a folder or a list file", got=str(src))
    if not paths:
        raise CloudfitInputError("no targets", key="--batch", expected="images with suffix " + ", ".join(IMAGE_SUFFIXES),
                                 got=str(src))
    exr_stems = {p.stem for p in paths if p.suffix.lower() == ".exr"}
    if src.is_dir():  # `cloudfit render` writes NAME.exr and its preview NAME.png: the EXR is the target
        paths = [p for p in paths if p.suffix.lower() == ".exr" or p.stem not in exr_stems]
    out: list[dict] = []
    seen: dict[str, Path] = {}
    for p in paths:
        name = p.stem
        if name in seen:
            raise CloudfitInputError("two targets with the same name", key="--batch", expected="unique file stems",
                                     got=f"{seen[name]} and {p}", fix="rename one (outputs go to OUT/<stem>/)")
        seen[name] = p
        scene = p.with_suffix(".toml")
        mask = p.with_name(p.stem + ".mask.png")
        out.append(dict(name=name, target=str(p), scene=str(scene) if scene.is_file() else None,
                        mask=str(mask) if mask.is_file() else None))
    return out


def _done(outdir: Path) -> dict | None:
    rep = outdir / "report.json"
    if rep.is_file() and not (outdir / "checkpoint.pt").is_file():
        try:
            return json.loads(rep.read_text())
        except (OSError, json.JSONDecodeError):
            return None
    return None


def _row(item: dict, rep: dict | None, error: str = "") -> dict:
    row = dict(name=item["name"], target=item["target"], error=error)
    if rep is not None:
        p = rep.get("parameters", {})
        m = rep.get("metrics", {})
        det = rep.get("uncertainty_method", {}).get("determination", {})
        row.update(status=rep.get("status"), message=rep.get("message"), time_s=rep.get("time_s"),
                   balls=rep.get("balls"), image_rel_rmse=m.get("image_rel_rmse"), cloud_rel_rmse=m.get("cloud_rel_rmse"),
                   ssim=m.get("ssim"), g=rep.get("physical", {}).get("g"), g_sigma=p.get("g", {}).get("sigma"),
                   g_statement=det.get("g", {}).get("statement"), albedo=rep.get("physical", {}).get("albedo"),
                   albedo_sigma=p.get("albedo", {}).get("sigma"),
                   optical_thickness=p.get("optical_thickness", {}).get("value"),
                   optical_thickness_sigma=p.get("optical_thickness", {}).get("sigma"))
        from cloudfit.fit.result import FitStatus

        row["exit_code"] = FitStatus[rep["status"]].exit_code if rep.get("status") in FitStatus.__members__ else 3
    else:
        row.update(status="error", exit_code=3)
    return row


def fit_target(item: dict, options_dict: dict, outroot: str, threads: int | None = None) -> dict:
    """Fit one target into OUT/NAME (resuming its checkpoint); returns its summary row. Bad input
    becomes the row's error (one line), never an exception."""
    import torch

    from cloudfit.fit import FitOptions, fit, load_target

    if threads:
        torch.set_num_threads(int(threads))
    outdir = Path(outroot) / item["name"]
    rep = _done(outdir)
    if rep is not None:
        return _row(item, rep)
    try:
        opts = FitOptions.from_dict(options_dict)
        target = load_target(item["target"], scene=item["scene"], mask=item["mask"], max_size=opts.max_size)
        fit(target, opts, outdir=outdir, resume=True, progress=False)
    except CloudfitInputError as exc:
        return _row(item, None, error=str(exc))
    return _row(item, _done(outdir))


def run_batch(source, outroot, options, workers: int = 1, ray_address: str | None = None) -> list[dict]:
    """Fit every target of ``source`` (folder or list file); returns the summary rows."""
    from cloudfit.imageio import atomic_path

    items = list_targets(source)
    outroot = Path(outroot)
    outroot.mkdir(parents=True, exist_ok=True)
    od = options.to_dict()
    rows: list[dict] = []
    if ray_address:
        try:
            import ray
        except ImportError:
            raise CloudfitInputError("Ray is not installed", key="--ray", expected="the ray package",
                                     got=ray_address, fix="pip install ray, or use --workers N for local processes") from None
        # the workers import cloudfit from the installed package (pip install -e . on every node) or,
        # for a source checkout, from the working directory shipped as the runtime_env
        root = Path(__file__).resolve().parents[2]
        ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True,
                 runtime_env={"working_dir": str(root), "excludes": ["out", ".git", "docs", "tests"]})
        task = ray.remote(num_cpus=1)(fit_target)
        refs = [task.remote(it, od, str(outroot), 1) for it in items]
        rows = list(ray.get(refs))
    elif workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(fit_target, it, od, str(outroot), 1) for it in items]
            for it, f in zip(items, futs, strict=True):
                rows.append(f.result())
                _log.info(f"{it['name']}: {rows[-1]['status']}")
    else:
        for it in items:
            rows.append(fit_target(it, od, str(outroot)))
            _log.info(f"{it['name']}: {rows[-1]['status']}" + (f" ({rows[-1]['error']})" if rows[-1]["error"] else ""))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    for name, text in (("summary.csv", buf.getvalue()), ("summary.json", json.dumps(rows, indent=1, default=str))):
        with atomic_path(outroot / name) as tmp:
            Path(tmp).write_text(text, encoding="utf-8")
    return rows
