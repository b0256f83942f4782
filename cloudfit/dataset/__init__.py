"""``cloudfit generate``: reproducible, labelled, resumable synthetic training data.

A dataset config (TOML, every key in docs/dataset.md) gives distributions for the scene parameters
(cloud type, ball count, g, albedo, extinction, sun, camera, sky). Sample ``i`` of a dataset with
global seed ``s`` depends only on ``(s, i)``: every drawn parameter has its own random stream
``numpy.random.SeedSequence([s, i], spawn_key=(crc32(name),))`` and the cloud is grown with a seed
drawn from it, so changing one distribution leaves the other parameters of every sample unchanged.
Rendering always runs on one torch thread, which makes a sample bit-identical on the same CPU and
library versions whichever process (in-process, local worker, Ray task) renders it.

Layout of a dataset directory::

    DATASET/dataset.json        format, config (with every default filled in), code version
    DATASET/manifest.jsonl      one line per sample, ordered by index (written when the run is complete)
    DATASET/manifest.parquet    the same as a table (when pyarrow is installed)
    DATASET/samples/0000042/    image.exr image.png mask.png scene.toml labels.json sample.json
    DATASET/.tmp/               samples being written (removed at the end)

Workers only render: they return a sample's files as bytes and the coordinating process commits
them: it writes them into ``.tmp/<id>-<pid>-<random>/`` (``sample.json``, holding every other
file's SHA-256, last), fsyncs and ``os.replace``-s the directory to ``samples/<id>``. A kill at any
moment therefore leaves each sample whole or absent, and no orphaned worker can write afterwards. A
rerun deletes ``.tmp``, re-checks the committed samples, renders only the missing ids and derives the
manifest from the sample directories, so it ends with the same bytes as an uninterrupted run.

Public API: ``load_config``, ``parse_config``, ``DEFAULT_CONFIG_TOML``, ``draw_parameters``,
``sample_scene``, ``render_sample_files``, ``commit_sample``, ``render_sample``, ``generate``,
``verify``, ``read_manifest``, ``add_generate_arguments``, ``generate_command``.

Modules (everything is re-exported here, so ``import cloudfit.dataset as D; D.generate(...)``; the
names are imported on first use, so that ``cloudfit --help`` does not load them)::

    distributions.py  Dist: the distribution of one drawn parameter and its TOML forms; Drawn: its schema
    config.py         the config sections (schema), parse_config, load_config, DEFAULT_CONFIG_TOML, drawn_keys
    sampling.py       sample_id, draw_parameters, scene_dict, sample_scene, _probe_scene
    sample.py         render_sample_files (one sample's render and encoding), SampleFiles, code_version
    store.py          commit_sample, prepare_output, scan_samples, the lock, the manifest, verify
    runners.py        Runner: InProcessRunner, ProcessPoolRunner, RayRunner; DatasetError, default_workers
    generation.py     generate (the orchestration), render_sample
    cli.py            add_generate_arguments, generate_command
"""

from __future__ import annotations

from typing import TYPE_CHECKING

# Each name below is imported from its module on first use (PEP 562), as in cloudfit.fit: importing
# the package (or one submodule, e.g. cloudfit.dataset.cli for the command line's parser) no longer
# imports every module. The names starting with _ are re-exported for the tests.
_EXPORTS = {
    "distributions": "Dist Drawn _is_num _parse_dist _parse_range",
    "config": "CameraDistSection CloudSection DEFAULT_CONFIG_TOML DatasetConfig DatasetFile DatasetSection "
              "MediumDistSection OutputDistSection RenderDistSection SECTIONS SkyDistSection SunDistSection "
              "config_markdown drawn_keys load_config parse_config _cloud_types _ms_methods _phase_models",
    "sampling": "ID_DIGITS draw_parameters sample_id sample_scene scene_dict _probe_scene _rng _scattering_angle_deg",
    "sample": "SAMPLE_FILES SampleFiles code_version render_sample_files _CODE_MODULES _json_bytes _mask_png "
              "_torch_threads",
    "store": "FORMAT_VERSION VerifyReport commit_sample prepare_output read_manifest scan_samples verify write_manifest "
             "_config_without_count _dataset_lock _dataset_record _fsync_dir _is_ours _is_sample_name _manifest_row "
             "_quick_check _sha256_file _write_parquet",
    "runners": "DatasetError InProcessRunner ProcessPoolRunner RayRunner Runner default_workers make_runner _THREAD_ENV "
               "_ray_render _single_thread_env _worker_init _worker_render",
    "generation": "GenerateReport generate render_sample _progress",
    "cli": "add_generate_arguments generate_command tomllib_dumps",
}
_LAZY = {name: f"cloudfit.dataset.{module}" for module, names in _EXPORTS.items() for name in names.split()}
# the public names, spelled out for readers and linters (tests/test_docs.py checks that the three lists agree)
__all__ = [
    "CameraDistSection", "CloudSection", "DEFAULT_CONFIG_TOML", "DatasetConfig", "DatasetError", "DatasetFile",
    "DatasetSection", "Dist", "Drawn", "FORMAT_VERSION", "GenerateReport", "ID_DIGITS", "InProcessRunner",
    "MediumDistSection", "OutputDistSection", "ProcessPoolRunner", "RayRunner", "RenderDistSection", "Runner",
    "SAMPLE_FILES", "SECTIONS", "SampleFiles", "SkyDistSection", "SunDistSection", "VerifyReport",
    "add_generate_arguments", "code_version", "commit_sample", "config_markdown", "default_workers",
    "draw_parameters", "drawn_keys", "generate", "generate_command", "load_config", "make_runner", "parse_config",
    "prepare_output", "read_manifest", "render_sample", "render_sample_files", "sample_id", "sample_scene",
    "scan_samples", "scene_dict", "tomllib_dumps", "verify", "write_manifest",
]

if TYPE_CHECKING:  # the same names for static readers: mkdocstrings (docs/api.md), type checkers, editors
    from cloudfit.dataset.distributions import (
        Dist, Drawn, _is_num as _is_num, _parse_dist as _parse_dist, _parse_range as _parse_range,
    )
    from cloudfit.dataset.config import (
        CameraDistSection, CloudSection, DEFAULT_CONFIG_TOML, DatasetConfig, DatasetFile, DatasetSection,
        MediumDistSection, OutputDistSection, RenderDistSection, SECTIONS, SkyDistSection, SunDistSection,
        config_markdown, drawn_keys, load_config, parse_config, _cloud_types as _cloud_types,
        _ms_methods as _ms_methods, _phase_models as _phase_models,
    )
    from cloudfit.dataset.sampling import (
        ID_DIGITS, draw_parameters, sample_id, sample_scene, scene_dict, _probe_scene as _probe_scene,
        _rng as _rng, _scattering_angle_deg as _scattering_angle_deg,
    )
    from cloudfit.dataset.sample import (
        SAMPLE_FILES, SampleFiles, code_version, render_sample_files, _CODE_MODULES as _CODE_MODULES,
        _json_bytes as _json_bytes, _mask_png as _mask_png, _torch_threads as _torch_threads,
    )
    from cloudfit.dataset.store import (
        FORMAT_VERSION, VerifyReport, commit_sample, prepare_output, read_manifest, scan_samples, verify,
        write_manifest, _config_without_count as _config_without_count, _dataset_lock as _dataset_lock,
        _dataset_record as _dataset_record, _fsync_dir as _fsync_dir, _is_ours as _is_ours,
        _is_sample_name as _is_sample_name, _manifest_row as _manifest_row, _quick_check as _quick_check,
        _sha256_file as _sha256_file, _write_parquet as _write_parquet,
    )
    from cloudfit.dataset.runners import (
        DatasetError, InProcessRunner, ProcessPoolRunner, RayRunner, Runner, default_workers, make_runner,
        _THREAD_ENV as _THREAD_ENV, _ray_render as _ray_render, _single_thread_env as _single_thread_env,
        _worker_init as _worker_init, _worker_render as _worker_render,
    )
    from cloudfit.dataset.generation import (
        GenerateReport, generate, render_sample, _progress as _progress,
    )
    from cloudfit.dataset.cli import (
        add_generate_arguments, generate_command, tomllib_dumps,
    )


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    elif name in _EXPORTS:  # a submodule not imported yet (``D.runners``)
        value = importlib.import_module(f"cloudfit.dataset.{name}")
    else:
        raise AttributeError(f"module 'cloudfit.dataset' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_EXPORTS))
