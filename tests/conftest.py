"""Strict test settings (STYLE.md habit 7): rank promotion raises; float64 per module on demand."""

import shutil
import types

import jax
import numpy as np
import pytest

from heartfem.app.schema import x64 as float64

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Enable float64 for one test and restore the previous setting afterwards."""
    with float64(True):
        yield


@pytest.fixture(scope="module")
def x64_module():
    """float64 for a whole module (its module-scoped fixtures build float64 models), restored after."""
    with float64(True):
        yield


@pytest.fixture(scope="session")
def compile_o0():
    """``compile_o0(f, *args)``: ``f`` jitted and compiled for ``args`` with LLVM at optimisation
    level 0 (call the result with any arguments of the same shapes).  For compile-bound tests —
    long time-stepping programs on tiny meshes — level 0 compiles in about half the time and
    computes the same function (tests/test_identify.py's cohort script sets the same level)."""

    def compile_(f, *args):
        return jax.jit(f).lower(*args).compile({"xla_backend_optimization_level": 0})

    return compile_


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def pytest_collection_modifyitems(config, items):
    """Run the ``slow``-marked tests first (a stable sort): with ``pytest -n 2`` the longest jobs
    then start at once on both workers instead of one of them landing last (the suite's wall time
    on CI is the longer worker's)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
    # tests sharing an expensive module fixture (a residual Jacobian compiling ~60 s, the Land beam
    # series ~40 s) run on
    # one worker (``--dist loadgroup``, pyproject.toml), instead of each worker compiling it again
    for item in items:
        for name in _SHARED_COMPILES.get(item.path.name, ()):
            if name in item.fixturenames:
                item.add_marker(pytest.mark.xdist_group(f"{item.path.stem}-{name}"))
                break


#: module-scoped fixtures whose compiled functions the tests using them share
_SHARED_COMPILES = {"test_identify.py": ("small", "scar"), "test_land2015.py": ("beam",)}


# ------------------------------------------------------------------------------ browser tests
def _decode_frame(payload: bytes) -> list:
    """viser's websocket wire format: [8 B msgpack size][8 B zstd size][zstd msgpack][pad to 8]
    [8-byte-aligned raw buffers]; returns the messages with binary placeholders replaced by bytes."""
    import msgspec
    import zstandard

    if isinstance(payload, str):
        payload = payload.encode("latin-1")
    n, m = int.from_bytes(payload[:8], "little"), int.from_bytes(payload[8:16], "little")
    body = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(payload[16:16 + m], max_output_size=n))
    off, bufs = 16 + m, []
    for length in body.get("binaryBufferLengths", ()):
        off += (-off) % 8
        bufs.append(payload[off:off + length])
        off += length

    def fill(v):
        if isinstance(v, dict):
            if "__binary_index" in v:
                return (v.get("dtype"), bufs[v["__binary_index"]])
            return {k: fill(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fill(x) for x in v]
        return v

    return [fill(msg) for msg in body.get("messages", ())]


def _mesh_vertices(messages, name: str = "/heart") -> list:
    """The float32 (V,3) vertex arrays sent for the scene node ``name`` in these messages."""
    out = []

    def walk(v, under=False):
        if isinstance(v, dict):
            here = under or v.get("name") == name
            for k, x in v.items():
                if k == "vertices" and here and isinstance(x, tuple):
                    out.append(np.frombuffer(x[1], np.float32).reshape(-1, 3))
                else:
                    walk(x, here)
        elif isinstance(v, list):
            for x in v:
                walk(x, under)

    for msg in messages:
        walk(msg)
    return out


def _port_open(port: int) -> bool:
    """Whether an app answers HTTP on the local port (its page)."""
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


def _open_local_page(browser, port: int, url: str, frames: list, external: list):
    """A 1200 × 800 page of ``browser`` on ``url`` that may fetch only from 127.0.0.1:``port`` (and
    data:/blob:): every other request is aborted and its URL appended to ``external``; every
    websocket frame received is appended to ``frames``. Returns the page once its canvas exists."""
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    page.set_default_timeout(30_000)

    def route(r):
        if r.request.url.startswith((f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", "data:", "blob:")):
            r.continue_()
        else:
            external.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.on("websocket", lambda ws: ws.on("framereceived", lambda f: frames.append(f)))
    page.goto(url)
    page.wait_for_selector("canvas")
    return page


@pytest.fixture(scope="session")
def viser_wire():
    """What the browser tests (test_view.py, test_identify_view.py) share: ``decode(frame)`` of a
    viser websocket frame, ``vertices(messages, name)`` of a mesh node, ``port_open(port)``,
    ``open_page(browser, port, url, frames, external)`` (a page that may fetch only from the app), and
    Debian's ``chromium`` with the launch flags of a headless software-GL run (no browser download)."""
    return types.SimpleNamespace(
        decode=_decode_frame, vertices=_mesh_vertices, port_open=_port_open, open_page=_open_local_page,
        chromium=shutil.which("chromium") or "/usr/bin/chromium",
        launch_args=["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"])
