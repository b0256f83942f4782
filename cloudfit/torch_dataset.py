"""A PyTorch ``Dataset`` over a dataset made by ``cloudfit generate`` (see docs/dataset.md).

    from cloudfit.torch_dataset import CloudDataset
    ds = CloudDataset("DATASET", labels=("medium_g", "medium_albedo", "medium_extinction_scale"))
    item = ds[0]   # {"image": (3, H, W) linear float32, "mask": (1, H, W), "alpha", "depth", "labels": (3,), ...}
    loader = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=2)

Items are read from ``samples/<id>/image.exr`` (linear radiance, alpha and the AOV layers) and the
labels from the manifest (the same values as ``labels.json``). The manifest is written when a run
has finished; an unfinished dataset is refused unless ``allow_incomplete=True``, which reads the
samples present so far.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from cloudfit.errors import CloudfitInputError

#: labels that are numbers (or lists of numbers) in every sample, in a fixed order; ``CloudDataset``
#: returns the requested ones as one float tensor. Categorical labels: ``cloud_type_index``.
DEFAULT_LABELS = ("medium_g", "medium_albedo", "medium_extinction_scale", "sun_elevation_deg", "sun_azimuth_deg",
                  "camera_azimuth_deg", "camera_elevation_deg", "cloud_n_balls", "cloud_type_index")

AOV_CHOICES = ("alpha", "depth", "mask", "components")


def _read_exr(path: Path) -> dict[str, np.ndarray]:
    from cloudfit.imageio import read_exr

    return read_exr(path)


class CloudDataset(Dataset):
    """Samples of a generated dataset.

    Args:
        root: the dataset directory (``cloudfit generate -o root``).
        labels: names of numeric labels (keys of ``labels.json``) returned, in this order, as the
            float tensor ``item["labels"]``; list-valued labels (e.g. ``camera_position_km``) are
            flattened. ``label_names`` gives the flattened names.
        aovs: which extra images to return: ``alpha`` (1, H, W), ``depth`` (1, H, W) km, ``mask``
            (1, H, W) 0/1, ``components`` (dict name -> (3, H, W) radiance per light path).
        indices: restrict to these sample indices (e.g. a train/validation split).
        transform: called on each item dict, returns the item (e.g. augmentation).
        dtype: floating dtype of the tensors.
        allow_incomplete: read the samples present when the manifest is missing (unfinished run).
    """

    def __init__(self, root: str | os.PathLike, labels: Sequence[str] = DEFAULT_LABELS,
                 aovs: Sequence[str] = ("alpha", "depth", "mask"), indices: Sequence[int] | None = None,
                 transform: Callable[[dict], dict] | None = None, dtype: torch.dtype = torch.float32,
                 allow_incomplete: bool = False):
        self.root = Path(root)
        if not (self.root / "dataset.json").is_file():
            raise CloudfitInputError("not a cloudfit dataset (no dataset.json)", file=str(self.root),
                                     fix="make one with: cloudfit generate -o DIR")
        self.meta = json.loads((self.root / "dataset.json").read_text(encoding="utf-8"))
        for a in aovs:
            if a not in AOV_CHOICES:
                raise CloudfitInputError("unknown AOV", key="aovs", expected="one of " + ", ".join(AOV_CHOICES), got=a)
        self.aovs = tuple(aovs)
        self.transform = transform
        self.dtype = dtype
        self.rows = self._load_rows(allow_incomplete)
        self.component_names = sorted({n for r in self.rows for n in r.get("labels", {}).get("components", [])})
        if indices is not None:
            by_index = {r["index"]: r for r in self.rows}
            missing = [i for i in indices if i not in by_index]
            if missing:
                raise CloudfitInputError("sample index not in the dataset", key="indices", expected=f"0..{len(self.rows) - 1}",
                                         got=missing[0])
            self.rows = [by_index[int(i)] for i in indices]
        self.label_keys = tuple(labels)
        self.label_names: list[str] = []
        if self.rows:
            first = self.rows[0]["labels"]
            for k in self.label_keys:
                if k not in first:
                    raise CloudfitInputError("unknown label", key=k, expected="a key of labels.json",
                                             got=k, fix="known: " + ", ".join(sorted(first)))
                v = first[k]
                if isinstance(v, list):
                    self.label_names += [f"{k}[{j}]" for j in range(len(v))]
                elif isinstance(v, (int, float)) and not isinstance(v, str):
                    self.label_names.append(k)
                else:
                    raise CloudfitInputError("label is not numeric", key=k, expected="a number or a list of numbers", got=v,
                                             fix="use e.g. cloud_type_index instead of cloud_type")
        self._label_table = np.array([self._label_vector(r["labels"]) for r in self.rows], dtype=np.float64).reshape(
            len(self.rows), len(self.label_names))

    def _load_rows(self, allow_incomplete: bool) -> list[dict]:
        from cloudfit.dataset import read_manifest, sample_id

        manifest = self.root / "manifest.jsonl"
        if manifest.is_file():
            return read_manifest(self.root)
        if not allow_incomplete:
            read_manifest(self.root)  # raises the explanatory error
        rows = []
        sdir = self.root / "samples"
        for name in sorted(os.listdir(sdir)) if sdir.is_dir() else []:
            d = sdir / name
            if len(name) == 7 and name.isdigit() and (d / "sample.json").is_file():
                labels = json.loads((d / "labels.json").read_text(encoding="utf-8"))
                rows.append({"id": sample_id(int(name)), "index": int(name), "path": f"samples/{name}", "labels": labels})
        return rows

    def _label_vector(self, labels: dict) -> list[float]:
        out: list[float] = []
        for k in self.label_keys:
            v = labels[k]
            out += [float(x) for x in v] if isinstance(v, list) else [float(v)]
        return out

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def label_table(self) -> np.ndarray:
        """(N, L) float64 array of the requested labels (e.g. for normalisation statistics)."""
        return self._label_table

    def raw_labels(self, i: int) -> dict[str, Any]:
        """Every label of item ``i`` as stored (strings included)."""
        return dict(self.rows[i]["labels"])

    def __getitem__(self, i: int) -> dict[str, Any]:
        row = self.rows[i]
        exr = _read_exr(self.root / row["path"] / "image.exr")

        def chw(a: np.ndarray) -> torch.Tensor:
            a = np.asarray(a, dtype=np.float32)
            t = torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1) if a.ndim == 3 else a[None]))
            return t.to(self.dtype)

        item: dict[str, Any] = {"id": row["id"], "index": row["index"], "image": chw(exr["RGB"]),
                                "labels": torch.as_tensor(self._label_table[i], dtype=self.dtype)}
        if "alpha" in self.aovs:
            item["alpha"] = chw(exr["A"])
        if "depth" in self.aovs:
            if "depth" not in exr:
                raise CloudfitInputError("no depth layer in the EXR (output.aovs = false)", file=str(self.root / row["path"]))
            item["depth"] = chw(exr["depth"])
        if "mask" in self.aovs:
            thr = float(self.meta["config"]["output"]["mask_alpha"])
            item["mask"] = chw(exr["mask"]) if "mask" in exr else chw((exr["A"] > thr).astype(np.float32))
        if "components" in self.aovs:
            # every sample gets the same keys (the union over the dataset's samples; a light path a
            # sample's method did not compute is zero), so that a DataLoader can batch them
            zero = torch.zeros_like(item["image"])
            item["components"] = {n: chw(exr[n]) if n in exr else zero.clone() for n in self.component_names}
        if self.transform is not None:
            item = self.transform(item)
        return item
