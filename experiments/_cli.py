"""The one command line of the scripts that keep their own options (table1, bench_step,
bench_identify and the multiresolution family).

Their options become an experiment config that runs through :mod:`heartfem.app.runner`, so such a
run is validated like any other and leaves its record — ``config.resolved.json``,
``provenance.json``, ``summary.json``, ``log.txt`` — in ``<output folder>/<name>-<config hash>/``
beside the script's own files, which stay where the options put them (``--out``).  Run through the
runner itself (``python -m experiments NAME CONFIG.toml``, no ``out`` key), a script writes its
files into the results folder instead, each listed in provenance.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from heartfem.app.config import ConfigError
from heartfem.app.defaults import cache_dir
from heartfem.app.runner import RunRecord, load_experiment, results_folder, run_experiment
from heartfem.app.schema import read_toml

__all__ = ["parser", "read_study", "run_options", "Outputs", "output_file"]


def parser(doc: str) -> argparse.ArgumentParser:
    """An argument parser described by the first line of the script's docstring."""
    return argparse.ArgumentParser(description=doc.splitlines()[0])


def read_study(path) -> dict:
    """The table of a study TOML file (errors name the file; exit status 2 like the runner's)."""
    try:
        return read_toml(path, ConfigError)[1]
    except (ConfigError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def run_options(experiment: str, data: dict, outputs, source: str = "<command line>") -> RunRecord:
    """Run ``experiment`` on the config ``{"name": experiment, **data, "experiment"}`` through the
    runner; its record goes to ``<outputs>/<name>-<config hash>/`` (``outputs``: the folder of the
    script's own files).  A bad option or key prints ``error: <source>: <key>: <message>`` and
    exits with status 2."""
    data = {"name": experiment, **data, "experiment": experiment}
    try:
        _, cfg = load_experiment(data, source=source)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    folder = results_folder(cfg, root=outputs)
    # the record of a re-run replaces the previous one whole (the script's own files, under
    # --out, are rewritten by the script anyway)
    record = run_experiment(cfg, out=folder, source=source, overwrite=True)
    print(f"run record: {folder}/", file=sys.stderr)
    return record


class Outputs:
    """Where a script writes its own files: ``out`` when given (the folder its command line names),
    else the run's results folder (each file then listed in provenance.json).  ``outputs(name)``
    returns the path and notes it in ``summary.json`` under ``outputs``; ``listed=False`` for a
    cache the next run should find again: in ``out`` when given, else in the project's cache
    folder (:func:`heartfem.app.defaults.cache_dir`) — a results folder is replaced whole by the
    next run of its config, so a cache there would be lost."""

    def __init__(self, ctx, out: str | None):
        self.ctx = ctx
        self.folder = Path(out) if out else ctx.folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.written: list[str] = []

    def __call__(self, name: str, listed: bool = True) -> Path:
        if not listed:
            return (self.folder if self.folder != self.ctx.folder else cache_dir("experiments")) / name
        inside = self.folder == self.ctx.folder
        path = self.ctx.path(name) if inside else self.folder / name
        # a file of the results folder by its name: the folder is written under another name
        # and renamed into place at the end (heartfem.app.results)
        shown = name if inside else str(path)
        if shown not in self.written:
            self.written.append(shown)
        self.ctx.summary["outputs"] = self.written
        return path


def output_file(ctx, out: str | None, default: str) -> Path:
    """The path of a script's one output file: ``out`` when given (its folder the script's output
    folder), else ``default`` in the run's results folder (listed in provenance.json)."""
    path = Path(out) if out else None
    return Outputs(ctx, path and str(path.parent))(path.name if path else default)
