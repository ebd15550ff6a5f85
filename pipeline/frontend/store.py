"""Embedded SQLite store of the front end's expensive results (issue 5, "Store and resumption").

One file (``OUT/camnet.sqlite``) holds four tables: ``features`` (per image),
``matches`` (per image pair), ``two_view`` (per pair and geometry setting) and
``pair_selection`` (the matching stage's candidate pairs). Every row is keyed by a
SHA-256 of what determines it:

- features: the image file's content hash, the ``features`` config section
  (``pipeline.frontend.features.feature_settings``: all of it but the thread count) and
  ``FEATURES_CODE_VERSION``;
- matches: the two feature keys (in order) and ``pipeline.frontend.matching.match_settings``
  (ratio, mutual check, matcher and the matching code's version; the other ``matching``
  settings choose or filter pairs and do not change a pair's matches);
- two-view: the match key, both cameras' intrinsics, distortion, gravity and gravity
  sigma, and the ``two_view`` config section;
- pair selection: every camera's feature key (None without features) and
  ``pipeline.frontend.matching.selection_settings`` (the retrieval's vocabulary is
  k-means on the images' descriptors: 1.7 s at 48 cameras, on every resumed run before).

So a changed setting or a changed image misses the store and is recomputed, while an
unchanged one is read back. Each ``put_*`` is one transaction: a run killed at any point
leaves every row either fully written or absent (SQLite's journal rolls back a
half-written transaction when the file is next opened), and the rerun recomputes only
the absent rows. The database runs in WAL mode with ``synchronous=NORMAL``: a commit is
durable across a crash or kill of the process (what resumption needs); after a power cut
the last commits may be lost, never the database's consistency, and a rerun recomputes
them. (``FULL`` would fsync every row: 7.5 ms each here, seconds per run.)

Arrays are stored as ``.npy`` bytes (dtype and shape preserved exactly).

Keypoint sizes (``ImageFeatures.sizes_px``, column ``sizes``) came with
``FEATURES_CODE_VERSION`` 2. A store written before has no such column: it is added
when the store is opened (``ALTER TABLE``, NULL in the old rows). The old rows are keyed
under version 1 and are never read by the new keys, so their images' features are
recomputed (with sizes) on the next run; a row without sizes under a current key
(written by an older program into a newer store) is a miss too, recomputed, never read
with unknown sizes.

The retrieval's image similarity (column ``image_similarity`` of ``pair_selection``, the
(N, N) matrix the matching stage's pair expansion ranks bridges by) came with
``SELECTION_CODE_VERSION`` 2 and is added the same way; older rows, under version 1,
are never read.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.frontend.features import ImageFeatures

__all__ = ["STORE_VERSION", "Store", "settings_key"]

logger = logging.getLogger(__name__)

#: Bumped when what is stored changes meaning: old rows then miss and are recomputed.
STORE_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS features (
    key TEXT PRIMARY KEY,
    image_sha256 TEXT NOT NULL,
    detector TEXT NOT NULL,
    width_px INTEGER NOT NULL,
    height_px INTEGER NOT NULL,
    keypoints BLOB NOT NULL,
    descriptors BLOB NOT NULL,
    seconds REAL NOT NULL,
    sizes BLOB
);
CREATE TABLE IF NOT EXISTS matches (
    key TEXT PRIMARY KEY,
    matches BLOB NOT NULL,
    seconds REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS two_view (
    key TEXT PRIMARY KEY,
    payload TEXT NOT NULL,
    seconds REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS pair_selection (
    key TEXT PRIMARY KEY,
    method TEXT NOT NULL,
    pairs BLOB NOT NULL,
    similarity BLOB NOT NULL,
    seconds REAL NOT NULL,
    image_similarity BLOB
);
"""


def _canonical(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return [_canonical(v) for v in obj.tolist()]
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (np.floating, float)):
        return repr(float(obj))
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj


def settings_key(kind: str, **parts: Any) -> str:
    """SHA-256 hex key of ``kind`` and the named parts (floats keyed by their repr).

    Examples
    --------
    >>> settings_key("x", a=1.0) == settings_key("x", a=1.0)
    True
    >>> settings_key("x", a=1.0) == settings_key("x", a=1.0 + 1e-15)
    False
    """
    text = json.dumps(
        {"kind": kind, "version": STORE_VERSION, "parts": _canonical(parts)},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(text.encode()).hexdigest()


def _to_npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _from_npy(b: bytes) -> np.ndarray:
    if not isinstance(b, bytes):
        raise TypeError(f"expected .npy bytes, got {type(b).__name__}")
    return np.load(io.BytesIO(b), allow_pickle=False)


def _matches_array(a: np.ndarray) -> np.ndarray:
    if a.ndim != 2 or a.shape[1] != 2 or a.dtype != np.int32:
        raise ValueError(f"matches must be (K, 2) int32, got {a.shape} {a.dtype}")
    return a


def _payload_dict(p: Any) -> dict:
    if not isinstance(p, dict):
        raise TypeError(f"two-view payload must be a JSON object, got {type(p).__name__}")
    return p


class Store:
    """The SQLite store of one output folder.

    Parameters
    ----------
    path : str or Path
        Database file; created (with its tables) if missing.

    Raises
    ------
    InputError
        If the file exists but is not a camnet store (e.g. corrupt); the message
        says to delete it or rerun with ``--force``.

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d, Store(Path(d) / "s.sqlite") as s:
    ...     s.put_matches("k", np.array([[0, 1]], np.int32), 0.1)
    ...     s.get_matches("k").tolist(), s.get_matches("missing")
    ([[0, 1]], None)
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._conn = sqlite3.connect(str(self.path), timeout=60.0, isolation_level=None)
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=NORMAL")
            self._conn.executescript(_SCHEMA)
            self._add_new_columns()
            check = self._conn.execute("PRAGMA quick_check").fetchone()[0]
        except sqlite3.DatabaseError as exc:
            raise InputError(
                f"{self.path}: not a usable camnet store ({exc}); delete it or rerun with --force"
            ) from None
        if check != "ok":
            raise InputError(
                f"{self.path}: store failed its integrity check ({check}); "
                "delete it or rerun with --force"
            )
        self.hits = 0
        self.misses = 0

    def _add_new_columns(self) -> None:
        """Give a store written before a column was added that column (module docstring)."""
        for table, column in (("features", "sizes"), ("pair_selection", "image_similarity")):
            cols = [r[1] for r in self._conn.execute(f"PRAGMA table_info({table})")]
            if column not in cols:
                self._conn.execute(f"ALTER TABLE {table} ADD COLUMN {column} BLOB")

    # -- lifecycle --------------------------------------------------------------

    def close(self) -> None:
        """Close the connection (checkpointing the WAL into the main file)."""
        if self._conn is not None:
            try:
                self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            finally:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _put(self, sql: str, params: tuple) -> None:
        conn = self._conn
        try:
            conn.execute("BEGIN IMMEDIATE")
            try:
                conn.execute(sql, params)
                conn.execute("COMMIT")
            except BaseException:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise
        except sqlite3.OperationalError as exc:  # disk full, read-only, I/O error
            raise InputError(f"{self.path}: cannot write the store ({exc})") from None

    def _decoded(self, table: str, key: str, decode):
        """``decode()`` of a stored row; a corrupt row is a miss (recomputed), with a warning."""
        try:
            return decode()
        except (ValueError, TypeError, EOFError, OSError, KeyError) as exc:
            logger.warning(
                "%s: %s row %s... is corrupt (%s); recomputing it", self.path, table, key[:12], exc
            )
            self.hits -= 1
            self.misses += 1
            return None

    def _get(self, sql: str, key: str):
        row = self._conn.execute(sql, (key,)).fetchone()
        if row is None:
            self.misses += 1
        else:
            self.hits += 1
        return row

    def count(self, table: str) -> int:
        """Number of rows of ``table`` (``features``, ``matches``, ``two_view`` or
        ``pair_selection``)."""
        if table not in ("features", "matches", "two_view", "pair_selection"):
            raise ValueError(
                f"unknown table {table!r}; known: features, matches, two_view, pair_selection"
            )
        return int(self._conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])

    # -- features ---------------------------------------------------------------

    def put_features(self, key: str, image_sha256: str, f: ImageFeatures, seconds: float):
        """Store the features of one image (one transaction)."""
        self._put(
            "INSERT OR REPLACE INTO features (key, image_sha256, detector, width_px, "
            "height_px, keypoints, descriptors, seconds, sizes) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                key,
                image_sha256,
                f.detector,
                int(f.width_px),
                int(f.height_px),
                _to_npy(np.asarray(f.keypoints_px, np.float64)),
                _to_npy(np.asarray(f.descriptors)),
                float(seconds),
                _to_npy(np.asarray(f.sizes_px, np.float64)),
            ),
        )

    def get_features(self, key: str) -> ImageFeatures | None:
        """The features stored under ``key``, or None (also for a row without sizes)."""
        row = self._get(
            "SELECT detector, width_px, height_px, keypoints, descriptors, sizes "
            "FROM features WHERE key = ?",
            key,
        )
        if row is None:
            return None
        if row[5] is None:
            logger.info(
                "%s: features row %s... has no keypoint sizes; recomputing it", self.path, key[:12]
            )
            self.hits -= 1
            self.misses += 1
            return None
        return self._decoded(
            "features",
            key,
            lambda: ImageFeatures(
                keypoints_px=_from_npy(row[3]),
                descriptors=_from_npy(row[4]),
                detector=row[0],
                width_px=int(row[1]),
                height_px=int(row[2]),
                sizes_px=_from_npy(row[5]),
            ),
        )

    # -- matches ----------------------------------------------------------------

    def put_matches(self, key: str, matches: np.ndarray, seconds: float) -> None:
        """Store the (K, 2) int32 match indices of one pair (one transaction)."""
        self._put(
            "INSERT OR REPLACE INTO matches VALUES (?, ?, ?)",
            (key, _to_npy(np.asarray(matches, np.int32).reshape(-1, 2)), float(seconds)),
        )

    def get_matches(self, key: str) -> np.ndarray | None:
        """The matches stored under ``key``, or None."""
        row = self._get("SELECT matches FROM matches WHERE key = ?", key)
        if row is None:
            return None
        return self._decoded("matches", key, lambda: _matches_array(_from_npy(row[0])))

    # -- two-view ---------------------------------------------------------------

    def put_two_view(self, key: str, payload: dict, seconds: float) -> None:
        """Store one pair's two-view result, a JSON-serialisable dict (one transaction)."""
        self._put(
            "INSERT OR REPLACE INTO two_view VALUES (?, ?, ?)",
            (key, json.dumps(payload, sort_keys=True), float(seconds)),
        )

    def get_two_view(self, key: str) -> dict | None:
        """The two-view result stored under ``key``, or None."""
        row = self._get("SELECT payload FROM two_view WHERE key = ?", key)
        if row is None:
            return None
        return self._decoded("two_view", key, lambda: _payload_dict(json.loads(row[0])))

    # -- pair selection ---------------------------------------------------------

    def put_pair_selection(
        self,
        key: str,
        pairs: np.ndarray,
        method: str,
        similarity: np.ndarray,
        seconds: float,
        image_similarity: np.ndarray | None = None,
    ) -> None:
        """Store the matching stage's candidate pairs (``frontend.matching.select_pairs``)."""
        self._put(
            "INSERT OR REPLACE INTO pair_selection "
            "(key, method, pairs, similarity, seconds, image_similarity) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (
                key,
                str(method),
                _to_npy(np.asarray(pairs, np.int32).reshape(-1, 2)),
                _to_npy(np.asarray(similarity, np.float64).reshape(-1)),
                float(seconds),
                None
                if image_similarity is None
                else _to_npy(np.asarray(image_similarity, np.float64)),
            ),
        )

    def get_pair_selection(
        self, key: str
    ) -> tuple[np.ndarray, str, np.ndarray, np.ndarray | None] | None:
        """``(pairs (P, 2) int32, method, similarity (P,), image_similarity (N, N) or None)``
        stored under ``key`` (the fields of ``frontend.matching.PairSelection``, in order),
        or None."""
        row = self._get(
            "SELECT method, pairs, similarity, image_similarity FROM pair_selection WHERE key = ?",
            key,
        )
        if row is None:
            return None

        def decode():
            pairs, sim = _matches_array(_from_npy(row[1])), _from_npy(row[2])
            if sim.shape != (len(pairs),):
                raise ValueError(f"{len(pairs)} pairs but {sim.shape} similarities")
            image_sim = None if row[3] is None else _from_npy(row[3])
            if image_sim is not None and (image_sim.ndim != 2 or len(set(image_sim.shape)) != 1):
                raise ValueError(f"image similarity of shape {image_sim.shape}, not (N, N)")
            return pairs, str(row[0]), sim, image_sim

        return self._decoded("pair_selection", key, decode)
