"""Disk cache of built Functions: hits, misses, concurrent builders, refused files, warm start."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from planner.cache import MAGIC, Bundle, DiskCache

ROOT = Path(__file__).resolve().parents[2]
VERSIONS = {"casadi": "a", "numpy": "b", "python": "c", "planner": "d"}


def _function(scale: float) -> ca.Function:
    x = ca.SX.sym("x", 2)
    return ca.Function("probe", [x], [scale * ca.sin(x)])


class Builder:
    def __init__(self, scale: float = 2.0) -> None:
        self.calls = 0
        self.scale = scale

    def __call__(self) -> Bundle:
        self.calls += 1
        return Bundle({"f": _function(self.scale)}, {"blob": b"\x00\x01payload"})


def _value(bundle: Bundle) -> np.ndarray:
    return np.array(bundle.functions["f"](np.array([0.3, -1.2]))).ravel()


def test_hit_in_a_new_cache_object(tmp_path):
    build = Builder()
    first = DiskCache(tmp_path, VERSIONS).get_or_build("probe", {"n": 1}, build)
    again = DiskCache(tmp_path, VERSIONS)
    got = again.get_or_build("probe", {"n": 1}, build)
    assert build.calls == 1 and (again.hits, again.misses) == (1, 0)
    np.testing.assert_array_equal(_value(got), _value(first))
    np.testing.assert_allclose(_value(got), 2.0 * np.sin([0.3, -1.2]))
    assert got.blobs == {"blob": b"\x00\x01payload"}


def test_a_deferred_function_is_deserialised_on_first_use(tmp_path):
    DiskCache(tmp_path, VERSIONS).get_or_build("probe", {"n": 1}, Builder())
    cache = DiskCache(tmp_path, VERSIONS)
    key = cache.key("probe", {"n": 1})
    got = cache.load(key, defer=("f",))
    assert "f" not in got.functions and got.names() == {"f"}
    np.testing.assert_allclose(np.array(got.function("f")([0.3, -1.2])).ravel(),
                               2.0 * np.sin([0.3, -1.2]))
    assert got.functions["f"] is got.function("f") and not got.deferred
    # a bundle still holding deferred text is stored whole
    again = cache.load(key, defer=("f",))
    cache.store(cache.key("copy", {}), again)
    copy = cache.load(cache.key("copy", {}))
    np.testing.assert_array_equal(_value(copy), _value(got))


@pytest.mark.parametrize("change", ["material", "casadi", "numpy", "python", "planner"])
def test_miss_on_changed_config_or_version(tmp_path, change):
    DiskCache(tmp_path, VERSIONS).get_or_build("probe", {"n": 1}, Builder())
    versions = dict(VERSIONS)
    material = {"n": 1}
    if change == "material":
        material = {"n": 2}
    else:
        versions[change] = "other"
    build = Builder(scale=3.0)
    got = DiskCache(tmp_path, versions).get_or_build("probe", material, build)
    assert build.calls == 1
    np.testing.assert_allclose(_value(got), 3.0 * np.sin([0.3, -1.2]))


def _bundle_file(directory: Path) -> Path:
    files = list(directory.glob("*.bundle"))
    assert len(files) == 1
    return files[0]


@pytest.mark.parametrize("damage", ["flip", "truncate", "foreign", "magic"])
def test_corrupt_or_foreign_file_is_refused_and_rebuilt(tmp_path, damage):
    mine = tmp_path / "mine"
    DiskCache(mine, VERSIONS).get_or_build("probe", {"n": 1}, Builder())
    path = _bundle_file(mine)
    data = bytearray(path.read_bytes())
    if damage == "flip":
        data[-5] ^= 0x01
    elif damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "magic":
        data[:len(MAGIC)] = b"X" * len(MAGIC)
    else:  # a valid file of another user's cache (another key), same name
        other = tmp_path / "other"
        DiskCache(other, VERSIONS).get_or_build("probe", {"n": 1},
                                                Builder(scale=-7.0))
        data = bytearray(_bundle_file(other).read_bytes())
    path.write_bytes(bytes(data))
    cache = DiskCache(mine, VERSIONS)
    build = Builder()
    got = cache.get_or_build("probe", {"n": 1}, build)
    assert build.calls == 1 and cache.refused == 1
    np.testing.assert_allclose(_value(got), 2.0 * np.sin([0.3, -1.2]))
    fresh = DiskCache(mine, VERSIONS)  # the rebuilt file is valid again
    fresh.get_or_build("probe", {"n": 1}, Builder())
    assert (fresh.hits, fresh.refused) == (1, 0)


def test_payload_is_data_only(tmp_path):
    """The signed payload is a JSON header, serialised Functions and raw blobs (no pickle)."""
    DiskCache(tmp_path, VERSIONS).get_or_build("probe", {"n": 1}, Builder())
    raw = _bundle_file(tmp_path).read_bytes()[len(MAGIC) + 32:]
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8: 8 + n])
    (name, size), = header["functions"]
    assert name == "f" and header["blobs"] == [["blob", len(b"\x00\x01payload")]]
    assert raw.endswith(b"\x00\x01payload")
    assert len(raw) == 8 + n + size + len(b"\x00\x01payload")


def test_directory_of_another_mode_is_not_used(tmp_path):
    d = tmp_path / "shared"
    d.mkdir(mode=0o777)
    d.chmod(0o777)
    build = Builder()
    cache = DiskCache(d, VERSIONS)
    cache.get_or_build("probe", {"n": 1}, build)
    cache.get_or_build("probe", {"n": 1}, build)
    assert build.calls == 2 and not list(d.iterdir())


_RACER = textwrap.dedent("""
    import sys, time
    import casadi as ca
    from planner.cache import Bundle, DiskCache

    def build():
        time.sleep(0.5)  # both processes are inside build at the same time
        x = ca.SX.sym("x", 2)
        return Bundle({"f": ca.Function("probe", [x], [2 * ca.sin(x)])}, {})

    c = DiskCache(sys.argv[1], {"v": "1"})
    b = c.get_or_build("probe", {"n": 1}, build)
    print(float(b.functions["f"]([0.3, -1.2])[0]), c.misses)
""")


def test_two_processes_building_at_once(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = [subprocess.Popen([sys.executable, "-c", _RACER, str(tmp_path)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    for out, _ in outs:
        value, misses = out.split()
        assert float(value) == pytest.approx(2.0 * np.sin(0.3)) and misses == "1"
    _bundle_file(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == [".key"]
    cache = DiskCache(tmp_path, {"v": "1"})
    cache.get_or_build("probe", {"n": 1}, Builder())
    assert (cache.hits, cache.refused) == (1, 0)


_START = textwrap.dedent("""
    import json, sys
    import numpy as np
    from planner import Planner, PlannerConfig
    from planner.cache import default_cache
    cfg = PlannerConfig(horizon_steps=10, max_obstacles=2, fallback_backends=("ipopt",))
    pl = Planner(cfg)
    ready = pl.wait_ready(120.0)  # the rest loads in the background
    n = cfg.horizon_steps
    x = np.array([0.2, -0.1, 0.9, 0.0, 0.1, 0.0, 0.0, 0.0])
    ref = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0])
    obs = np.zeros((2, n + 1, 3)); obs[0] = [1.0, 0.0, 1.0]
    plan = pl.solve(x, np.array(cfg.u_ref), ref, obs, np.full((2, n + 1), 0.5),
                    np.array([True, False]))
    c = default_cache()
    print(json.dumps({"ready": ready and pl.ready,
                      "hits": c.hits, "misses": c.misses, "refused": c.refused,
                      "symbolic": "_symbolic_built" in pl.problem.__dict__,
                      "backends": [b.name for b in pl.backends],
                      "u": plan.u_traj.tolist(), "status": plan.status}))
""")


def test_second_start_loads_everything_from_the_cache(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PLANNER_CACHE_DIR=str(tmp_path))

    def start() -> dict:
        out = subprocess.run([sys.executable, "-c", _START], env=env, capture_output=True,
                             text=True, timeout=300, check=True)
        return json.loads(out.stdout.splitlines()[-1])

    cold, warm = start(), start()
    assert cold["ready"] and warm["ready"]
    assert cold["misses"] > 0 and cold["symbolic"]
    # every load a hit (fewer loads than the cold start's: beside a compiled twin in the
    # cache the interpreted Function is not needed)
    assert warm["misses"] == 0 and warm["refused"] == 0 and warm["hits"] > 0
    assert not warm["symbolic"]  # nothing was rebuilt from expressions
    assert warm["backends"] == cold["backends"] == ["sqp_rti_hpipm", "ipopt"]
    assert warm["status"] == cold["status"] == "ok"
    np.testing.assert_array_equal(warm["u"], cold["u"])


def test_build_key_ignores_runtime_fields_only():
    from dataclasses import replace

    from planner import PlannerConfig
    from planner.config import RUNTIME_FIELDS
    base = PlannerConfig()
    assert replace(base, deadline_ms=5.0, fallback_backends=(), rti_max_iterations=2
                   ).build_material() == base.build_material()
    assert replace(base, q_x=(1.0,) * 8).build_material() != base.build_material()
    assert replace(base, max_obstacles=2).build_material() != base.build_material()
    assert "deadline_ms" in base.build_material("deadline_ms")
    assert not RUNTIME_FIELDS & set(base.build_material())


def test_a_cold_start_says_so_once(tmp_path, monkeypatch, caplog):
    from planner import Planner, PlannerConfig
    from planner.backends.rti import SqpRtiHpipm
    monkeypatch.setenv("PLANNER_CACHE_DIR", str(tmp_path))
    cfg = PlannerConfig(horizon_steps=10, max_obstacles=2, fallback_backends=())
    assert not SqpRtiHpipm.is_cached(cfg)
    with caplog.at_level("WARNING", logger="planner.planner"):
        Planner(cfg).wait_ready()
    assert [r for r in caplog.records if "not in the disk cache" in r.getMessage()]
    assert SqpRtiHpipm.is_cached(cfg)
    caplog.clear()
    with caplog.at_level("WARNING", logger="planner.planner"):
        Planner(cfg).wait_ready()
    assert not [r for r in caplog.records if "not in the disk cache" in r.getMessage()]
    assert not SqpRtiHpipm.is_cached(PlannerConfig(horizon_steps=11, max_obstacles=2))


def _aged(path: Path, seconds_ago: float) -> None:
    t = path.stat().st_mtime - seconds_ago
    os.utime(path, (t, t))


def test_the_least_recently_used_bundles_are_evicted_past_the_limit(tmp_path):
    """Three bundles fit; a fourth pushes out the one used longest ago, not one just loaded
    and never the one just written; the evicted one is rebuilt on its next use."""
    big = Bundle({"f": _function(1.0)}, {"blob": bytes(100_000)})
    writer = DiskCache(tmp_path, VERSIONS, max_bytes=350_000)
    keys = [writer.key("probe", {"n": n}) for n in range(4)]
    for age, key in zip((300.0, 200.0, 100.0), keys[:3], strict=True):
        assert writer.store(key, big)
        _aged(writer.path(key), age)
    assert writer.evicted == 0
    assert writer.load(keys[0]) is not None  # the oldest, used now: it stays
    assert writer.store(keys[3], big)
    left = {k for k in keys if writer.path(k).exists()}
    assert left == {keys[0], keys[2], keys[3]}
    assert writer.evicted == 1
    build = Builder()
    writer.get_or_build("probe", {"n": 1}, build)
    assert build.calls == 1


def test_a_bundle_larger_than_the_limit_is_still_kept(tmp_path):
    cache = DiskCache(tmp_path, VERSIONS, max_bytes=1_000)
    key = cache.key("probe", {"n": 9})
    assert cache.store(key, Bundle({"f": _function(1.0)}, {"blob": bytes(50_000)}))
    assert cache.path(key).exists() and cache.load(key) is not None


def test_a_bad_size_limit_names_the_variable(monkeypatch):
    from planner.cache import MAX_MB_ENV, cache_max_bytes

    monkeypatch.setenv(MAX_MB_ENV, "lots")
    with pytest.raises(ValueError, match=MAX_MB_ENV):
        cache_max_bytes()
    monkeypatch.setenv(MAX_MB_ENV, "64")
    assert cache_max_bytes() == 64_000_000
