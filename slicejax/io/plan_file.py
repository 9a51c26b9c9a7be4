"""Plan files: an acquisition plan (:class:`Plan`, made by :func:`slicejax.runner.plan.make_plan`)
as ``.json`` (one object) or ``.h5`` (the same keys as attributes, tables as JSON, and
``initial_directions`` as a dataset); layouts in docs/formats.md and docs/device-protocol.md.

A plan file carries ``format = "slicejax-plan"`` and ``format_version``; :func:`read_plan`
rejects anything else, and anything a plan cannot hold (a budget beyond the placement,
algorithm parameters out of range, initial directions that are not the placement's
intersections), with a one-line :class:`PlanError`. :meth:`Plan.fingerprint` is the plan's
identity, recorded in the journal of every acquisition of it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import slicejax
from slicejax.errors import InputError
from slicejax.io.device_profile import DeviceProfile, ProfileError, profile_from_dict
from slicejax.io.files import Advised, atomic_path, atomic_write
from slicejax.pipeline import AlgorithmError, AlgorithmParams, structure_for
from slicejax.pipeline import check_algorithm as _check_algorithm
from slicejax.slices import Placement, PlacementError
from slicejax.transform import TransformSpec

__all__ = [
    "PLAN_FORMAT",
    "PLAN_VERSION",
    "ORDERING",
    "PlanError",
    "check_budget",
    "check_algorithm",
    "Plan",
    "write_plan",
    "read_plan",
]

PLAN_FORMAT = "slicejax-plan"
PLAN_VERSION = 1
ORDERING = "slice-sweeps-greedy-2opt/1"  # the rule of slicejax.runner.plan.order_batch; plans of another are refused


class PlanError(Advised, InputError):
    """A plan file is unreadable, malformed or of another version, or a budget or algorithm
    parameter is out of bounds (one-line message)."""


def check_budget(n, placement: Placement) -> int:
    """``n`` as an int, refused (one line) unless it is an integer the placement can hold:
    at most its number of distinct samples (beyond, the sampler's int32 counts would wrap)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise PlanError(f"n = {str(n)[:40]!r} is not an integer budget")
    cap = int(structure_for(placement).n_samples)
    if n > cap:
        raise PlanError(f"n = {n} is more than the {cap} distinct samples of the placement "
                        f"e_s={placement.e_s:g}, a_s={placement.a_s:g}; choose n <= {cap} or a denser "
                        f"placement (smaller e_s / a_s)", "denser_placement",
                        n=int(n), cap=cap, e_s=placement.e_s, a_s=placement.a_s)
    return int(n)


def check_algorithm(k, p1, p2) -> AlgorithmParams:
    """:func:`slicejax.pipeline.check_algorithm` as a PlanError."""
    try:
        return _check_algorithm(k, p1, p2)
    except AlgorithmError as e:
        raise PlanError(str(e)) from None


@dataclass(frozen=True, eq=False)
class Plan:
    """An acquisition plan.

    Attributes:
        n: sample budget.
        placement: slice placement (degrees).
        algorithm: Algorithm 1's parameters.
        n0: number of initial samples (slice intersections).
        initial_directions: (n0, 4) initial direction pairs in measurement order, degrees.
        profile: the device profile the order and the estimate use.
        table: the placement table the placement came from ("" when given explicitly).
        estimate: time and travel estimate (see :func:`make_plan`); may be empty.
        ordering: name and version of the ordering rule.
        transform: the value transform of the sampler's decisions (and the reconstruction's
            default); plans written before transforms have "none".
        created: ISO time of creation.
        slicejax_version: the version that wrote it.
    """

    n: int
    placement: Placement
    algorithm: AlgorithmParams
    n0: int
    initial_directions: np.ndarray
    profile: DeviceProfile
    table: str = ""
    estimate: dict = field(default_factory=dict)
    ordering: str = ORDERING
    transform: TransformSpec = TransformSpec()
    created: str = ""
    slicejax_version: str = slicejax.__version__

    def fingerprint(self) -> str:
        """sha256 of what decides the measurements (not the estimate or the file's path):
        a journal written for one plan is only resumed with a plan of equal fingerprint."""
        prof = {k: v for k, v in self.profile.to_dict().items() if k != "path"}
        # numbers normalised so that a hand-edited 28 and a written 28.0 are the same plan
        pl = {k: (v if isinstance(v, bool) else [float(e) for e in v] if isinstance(v, list) else float(v))
              for k, v in self.placement.to_dict().items()}
        al = {"k": float(self.algorithm.k), "p1": int(self.algorithm.p1), "p2": int(self.algorithm.p2)}
        core = {"n": int(self.n), "placement": pl, "algorithm": al, "ordering": self.ordering,
                "profile": prof, "initial": np.asarray(self.initial_directions).tolist()}
        if self.transform.kind != "none":  # plans from before transforms keep their fingerprint
            core["transform"] = self.transform.to_dict()
        return hashlib.sha256(json.dumps(core, sort_keys=True).encode()).hexdigest()

    def header(self) -> dict:
        """Everything but the initial directions, as plain JSON."""
        return {
            "format": PLAN_FORMAT, "format_version": PLAN_VERSION,
            "slicejax_version": self.slicejax_version, "created": self.created,
            "n": self.n, "n0": self.n0, "placement": self.placement.to_dict(),
            "table": self.table, "algorithm": self.algorithm.to_dict(),
            "ordering": self.ordering, "profile": self.profile.to_dict(),
            "transform": self.transform.to_dict(), "estimate": self.estimate,
        }

    def summary(self) -> dict:
        """The ``--json`` object of ``slicejax plan``."""
        e = self.estimate
        return {
            "n": self.n, "e_s": self.placement.e_s, "a_s": self.placement.a_s,
            "theta_max": self.placement.theta_max, "n0": self.n0,
            "algorithm": self.algorithm.to_dict(), "table": self.table,
            "profile": self.profile.name, "ordering": self.ordering, "transform": self.transform.to_dict(),
            "estimated_hours": e.get("hours"), "estimated_hours_naive": e.get("hours_naive"),
            "travel_deg": e.get("travel_deg"), "travel_deg_naive": e.get("travel_deg_naive"),
            "estimate_material": e.get("material"), "fingerprint": self.fingerprint(),
        }


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def write_plan(plan: Plan, path) -> Path:
    """Write a plan as JSON (``.json``) or HDF5 (``.h5``/``.hdf5``), atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".json", ".h5", ".hdf5"):
        raise PlanError(f"{path}: a plan is .json or .h5")
    head = plan.header()
    if suffix == ".json":
        obj = {**head, "initial_directions": np.asarray(plan.initial_directions).tolist()}
        with atomic_write(path, "w") as f:
            f.write(json.dumps(obj, indent=1, default=_json_default) + "\n")
    else:
        import h5py

        with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
            for k, v in head.items():
                f.attrs[k] = v if isinstance(v, (str, int, float)) else json.dumps(v, default=_json_default)
            f.create_dataset("initial_directions", data=np.asarray(plan.initial_directions, np.float64))
    return path


# written as they are by write_plan, never as JSON (a table path may start with "[")
_STRING_ATTRS = ("format", "slicejax_version", "created", "table", "ordering")


def _load_raw(path: Path) -> dict:
    if not path.is_file():
        raise PlanError(f"{path}: no such plan file")
    if path.suffix.lower() == ".json":
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise PlanError(f"{path}: not a JSON plan ({e.__class__.__name__}: {e})") from None
        if not isinstance(d, dict):
            raise PlanError(f"{path}: not a JSON plan (top level is {type(d).__name__})")
        return d
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError:
        raise PlanError(f"{path}: not an HDF5 or JSON plan") from None
    with f:
        d = {}
        for k, v in f.attrs.items():
            v = v.decode() if isinstance(v, bytes) else v
            # startswith, not v[:1] in "{[": "" is in every string, and the table is often ""
            if isinstance(v, str) and k not in _STRING_ATTRS and v.startswith(("{", "[")):
                try:
                    v = json.loads(v)
                except json.JSONDecodeError:
                    raise PlanError(f"{path}: attribute {k!r} is not valid JSON") from None
            d[k] = v.item() if isinstance(v, np.generic) else v
        if "initial_directions" in f:
            d["initial_directions"] = f["initial_directions"][...]
    return d


def _need(path, d: dict, key: str, types, what: str):
    if key not in d:
        raise PlanError(f"{path}: missing {key!r} ({what})")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, types):
        raise PlanError(f"{path}: {key} = {str(v)[:60]!r} is not {what}")
    return v


def read_plan(path) -> Plan:
    """Read and validate a plan file.

    Raises:
        PlanError: one line naming the file and what is wrong (no such file, not JSON/HDF5,
            other format, other format_version, missing or bad key, directions that are not
            the placement's intersections).
    """
    path = Path(path)
    d = _load_raw(path)
    fmt = d.get("format")
    if fmt != PLAN_FORMAT:
        raise PlanError(f"{path}: format is {fmt!r}, expected {PLAN_FORMAT!r}")
    ver = d.get("format_version")
    if ver != PLAN_VERSION:
        raise PlanError(f"{path}: plan format_version {ver!r}; this slicejax "
                        f"{slicejax.__version__} reads version {PLAN_VERSION}")
    n = _need(path, d, "n", int, "a positive integer budget")
    pl = _need(path, d, "placement", dict, "a placement table {e_s, a_s, theta_max, min_step, hv}")
    try:
        placement = Placement(**pl)
    except TypeError as e:
        raise PlanError(f"{path}: placement {pl!r} is invalid ({e})") from None
    except PlacementError as e:
        raise PlanError(f"{path}: {e}") from None
    al = _need(path, d, "algorithm", dict, "a table {k, p1, p2}")
    if set(al) - {"k", "p1", "p2"}:
        raise PlanError(f"{path}: algorithm has unknown keys {sorted(set(al) - {'k', 'p1', 'p2'})}; "
                        f"expected k, p1, p2")
    default = AlgorithmParams()
    from slicejax.sampling import BudgetError, schedule

    try:
        algo = check_algorithm(al.get("k", default.k), al.get("p1", default.p1), al.get("p2", default.p2))
    except PlanError as e:
        raise PlanError(f"{path}: algorithm: {e}") from None
    try:
        n = check_budget(n, placement)
    except PlanError as e:
        raise e.within(f"{path}: ") from None
    st = structure_for(placement)
    try:
        schedule(n, st.n0, algo.k, algo.p1, algo.p2)
    except (BudgetError, TypeError, ValueError) as e:
        raise PlanError(f"{path}: {e}") from None
    try:
        profile = profile_from_dict(_need(path, d, "profile", dict, "a device profile table"),
                                    f"{path}: profile")
    except ProfileError as e:
        raise PlanError(str(e)) from None
    ordering = _need(path, d, "ordering", str, "an ordering name")
    if ordering != ORDERING:
        raise PlanError(f"{path}: ordering {ordering!r} is not {ORDERING!r} (written by another slicejax?)")
    raw = d.get("initial_directions")
    try:
        init = np.asarray(raw, np.float64)
    except (TypeError, ValueError):
        raise PlanError(f"{path}: initial_directions is not an (n0, 4) array of degrees") from None
    if init.ndim != 2 or init.shape[1:] != (4,) or not np.all(np.isfinite(init)):
        raise PlanError(f"{path}: initial_directions has shape {init.shape}, expected ({st.n0}, 4) finite degrees")
    ids = st.sample_ids(init)
    if len(init) != st.n0 or np.any(ids < 0) or len(np.unique(ids)) != len(ids) or \
            not np.all(st.initial[ids]):
        raise PlanError(f"{path}: initial_directions are not the {st.n0} slice intersections of "
                        f"e_s={placement.e_s:g}, a_s={placement.a_s:g}")
    est = d.get("estimate", {})
    if not isinstance(est, dict):
        raise PlanError(f"{path}: estimate must be a table")
    n0 = d.get("n0", st.n0)
    if n0 != st.n0:
        raise PlanError(f"{path}: n0 = {n0!r} but the placement has {st.n0} intersections")
    tr = d.get("transform", {"kind": "none", "rel": TransformSpec().rel})
    if not isinstance(tr, dict) or set(tr) != {"kind", "rel"} or isinstance(tr["rel"], bool) \
            or not isinstance(tr["rel"], (int, float)) or not isinstance(tr["kind"], str):
        raise PlanError(f"{path}: transform = {str(tr)[:60]!r} is not a table {{kind, rel}}")
    try:
        transform = TransformSpec.from_dict(tr)
    except ValueError as e:
        raise PlanError(f"{path}: transform: {e}") from None
    return Plan(n=n, placement=placement, algorithm=algo, n0=st.n0, initial_directions=init, transform=transform,
                profile=profile, table=str(d.get("table", "")), estimate=est, ordering=ordering,
                created=str(d.get("created", "")),
                slicejax_version=str(d.get("slicejax_version", "")))
