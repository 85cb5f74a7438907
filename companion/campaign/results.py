"""The results folder: one Parquet file per finished run, the spec, the summary, figures.

Layout of RESULTS/:
  spec.toml          the spec as given (replay reads it back; its hash is in every row)
  rows/<variant>-<seed>.parquet   one row each, written to a temporary name and renamed,
                     so an interrupted campaign leaves whole files only and a (variant,
                     seed) can never be written twice; ``pyarrow.parquet.read_table(
                     "RESULTS/rows")`` or ``pandas.read_parquet`` reads them all
  summary.json, *.png, worst/<variant>-<seed>/ (re-flown worst runs with logs), workers.log
One file per run costs a few kB and a directory listing on resume; it needs no lock and no
footer rewrite, which a single appended Parquet file would.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from companion.campaign.run import VEHICLE_COLUMNS

logger = logging.getLogger(__name__)

_F = pa.float64()
_LF = pa.list_(pa.float64())
_NAME = re.compile(r"^(?P<variant>[a-z-]+)-(?P<seed>\d+)\.parquet$")

SCHEMA = pa.schema([
    ("spec_hash", pa.string()), ("seed", pa.int64()), ("variant", pa.string()),
    ("family", pa.string()), ("n_obstacles", pa.int32()), ("avoidable", pa.bool_()),
    ("avoid_need_m", _F), ("avoid_reach_m", _F), ("avoid_slack_m", _F),
    ("time_to_arrival_s", _F), ("rel_speed_m_s", _F), ("miss_m", _F),
    ("vehicle_preset", pa.string()),
    *[(f"v_{k}", _F) for k in VEHICLE_COLUMNS],
    ("v_drag_x_per_s", _F), ("v_drag_y_per_s", _F), ("v_drag_z_per_s", _F),
    *[(f"link_{d}_{k}", _F) for d in ("to", "from") for k in ("loss", "latency_ms",
                                                             "jitter_ms")],
    ("trk_noise_m", _F), ("trk_rate_hz", _F), ("trk_dropout", _F),
    ("trk_first_detection", pa.string()), ("trk_detection_delay_s", _F),
    ("obs_id", pa.list_(pa.int32())), ("obs_kind", pa.list_(pa.string())),
    ("obs_r_obs_m", _LF), ("obs_miss_m", _LF), ("obs_time_to_arrival_s", _LF),
    ("obs_rel_speed_m_s", _LF), ("obs_min_distance_m", _LF),
    ("min_margin_m", _F), ("min_distance_m", _F), ("worst_obstacle_id", pa.int32()),
    ("radius_violations", pa.int32()), ("collisions", pa.int32()),
    ("violated", pa.bool_()), ("collided", pa.bool_()),
    ("solve_ms_median", _F), ("solve_ms_p99", _F), ("solve_ms_max", _F),
    ("deadline_misses", pa.int32()), ("flagged_plans", pa.int32()),
    ("safety_transitions", pa.string()), ("failsafe", pa.bool_()),
    ("end_reason", pa.string()), ("lockstep_timeouts", pa.int32()),
    ("sim_time_s", _F), ("cycles", pa.int32()), ("wall_time_s", _F), ("setup_s", _F),
    ("connect_s", _F), ("stream_s", _F), ("flight_s", _F), ("teardown_s", _F),
    ("failure", pa.string()), ("params_json", pa.string()),
])


class ResultsError(ValueError):
    """A results folder that cannot be used as asked."""


class ResultsDir:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.rows_dir = self.path / "rows"

    @property
    def spec_path(self) -> Path:
        return self.path / "spec.toml"

    def prepare(self, spec_text: str, spec_hash: str, *, resume: bool) -> None:
        """Create the folder, or check that a resumed one holds the same spec."""
        done = self.done_keys()
        if done and not resume:
            raise ResultsError(f"{self.path} already holds {len(done)} runs; pass --resume "
                               "to continue it or choose another --out")
        if done:
            hashes = self.spec_hashes()
            if hashes != {spec_hash}:
                raise ResultsError(f"{self.path} holds runs of spec {sorted(hashes)}, not "
                                   f"{spec_hash}: the spec changed")
        self.rows_dir.mkdir(parents=True, exist_ok=True)
        for stale in self.rows_dir.glob(".tmp-*"):
            stale.unlink(missing_ok=True)
        self.spec_path.write_text(spec_text, encoding="utf-8")

    def row_path(self, variant: str, seed: int) -> Path:
        return self.rows_dir / f"{variant}-{seed}.parquet"

    def write_row(self, row: dict[str, Any]) -> Path:
        """Write one run's row atomically (temporary file, then rename)."""
        table = pa.Table.from_pylist([{k: row.get(k) for k in SCHEMA.names}], schema=SCHEMA)
        final = self.row_path(row["variant"], int(row["seed"]))
        tmp = self.rows_dir / f".tmp-{os.getpid()}-{final.name}"
        pq.write_table(table, tmp)
        os.replace(tmp, final)
        return final

    def done_keys(self) -> set[tuple[str, int]]:
        """(variant, seed) of every finished run, from the file names."""
        if not self.rows_dir.is_dir():
            return set()
        out = set()
        for p in self.rows_dir.iterdir():
            m = _NAME.match(p.name)
            if m:
                out.add((m["variant"], int(m["seed"])))
        return out

    def read(self) -> pa.Table:
        files = sorted(p for p in self.rows_dir.glob("*.parquet") if _NAME.match(p.name))
        if not files:
            return SCHEMA.empty_table()
        return pa.concat_tables([pq.read_table(p, schema=SCHEMA) for p in files])

    def rows(self) -> list[dict[str, Any]]:
        return self.read().to_pylist()

    def spec_hashes(self) -> set[str]:
        return set(self.read().column("spec_hash").to_pylist())
