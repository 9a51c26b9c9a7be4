"""``slicejax info FILE`` (what a slicejax file holds) and ``slicejax cache list|clean``
(the on-disk caches: :mod:`slicejax.io.cache`)."""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

from slicejax.cli.main import UserError

__all__ = ["register", "cmd_info", "cmd_cache", "parse_size", "parse_age"]

# attributes worth a line of their own (the rest is listed under "other attributes")
_PROVENANCE = ("slicejax_version", "command", "git_commit", "git_commits", "created", "updated",
               "source", "source_kind", "source_path", "material", "device", "tabulated")


def register(sub) -> None:
    p = sub.add_parser("info", help="what a slicejax file holds: format, version, provenance, "
                       "datasets, a journal's state")
    p.add_argument("file", metavar="FILE", help="RUN.h5, BRDF.h5, FIT.h5, a journal, a study's "
                   "results.h5 or a plan (.json)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("cache", help="list or clean slicejax's on-disk caches "
                       "($SLICEJAX_CACHE, else $XDG_CACHE_HOME/slicejax, else ~/.cache/slicejax)")
    csub = p.add_subparsers(dest="cache_command", metavar="ACTION", required=True)
    q = csub.add_parser("list", help="entries per namespace with their sizes")
    q.add_argument("--namespace", help="only this namespace (reference, jax, capacity)")
    q.add_argument("--entries", action="store_true", help="every entry, not only the totals")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_cache)
    q = csub.add_parser("clean", help="delete entries: older than an age, and/or the least recently "
                        "used until the cache fits a size")
    q.add_argument("--older-than", metavar="AGE", help="e.g. 30d, 12h, 90m (last use: modification time)")
    q.add_argument("--max-size", metavar="SIZE", help="e.g. 5G, 500M: keep the most recently used entries within it")
    q.add_argument("--all", action="store_true", help="delete every entry")
    q.add_argument("--namespace", help="only this namespace")
    q.add_argument("--dry-run", action="store_true", help="say what would be deleted, delete nothing")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_cache)


# --------------------------------------------------------------------------- info


def _plain(v):
    """An HDF5 attribute as JSON-able data (JSON strings decoded)."""
    import numpy as np

    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        return v.tolist() if v.size <= 16 else f"array {v.shape} {v.dtype}"
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except ValueError:
            return v
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


def _h5_info(path: Path) -> dict:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise UserError(f"{path}: not an HDF5 file ({e.__class__.__name__})") from None
    with f:
        attrs = {k: _plain(v) for k, v in f.attrs.items()}
        datasets = []

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                d = {"name": name, "shape": list(obj.shape), "dtype": str(obj.dtype)}
                if "units" in obj.attrs:
                    d["units"] = _plain(obj.attrs["units"])
                datasets.append(d)

        f.visititems(visit)
    fmt = attrs.pop("format", None)
    if fmt is None and "config" in attrs and any(d["name"] == "err" for d in datasets):
        fmt = "slicejax-placement-study"
    if fmt is None:
        raise UserError(f"{path}: an HDF5 file without a slicejax format attribute "
                        "(expected RUN.h5, BRDF.h5, FIT.h5, a journal or a study's results.h5)")
    out = {"file": str(path), "format": fmt, "format_version": attrs.pop("format_version", None),
           "bytes": path.stat().st_size}
    out["provenance"] = {k: attrs.pop(k) for k in _PROVENANCE if k in attrs}
    if "journal_state" in attrs:
        out["journal"] = {k: attrs.pop(k) for k in ("journal_state", "stop_reason", "device",
                                                    "device_info", "device_changes")
                          if k in attrs}
    if fmt == "slicejax-placement-study":
        with h5py.File(path, "r") as f:
            done, skipped = f["done"][...], f["skipped"][...]
        total = int((~skipped).sum()) * done.shape[0]
        out["study"] = {"cells_done": int((done & ~skipped[None]).sum()), "cells_total": total,
                        "complete": bool(done.all()),
                        "shape_m_a_e_n": list(done.shape)}
    out["datasets"] = datasets
    out["other_attributes"] = attrs
    return out


def _json_info(path: Path) -> dict:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise UserError(f"{path}: not a slicejax JSON file ({e.__class__.__name__})") from None
    if not isinstance(d, dict) or not str(d.get("format", "")).startswith("slicejax"):
        raise UserError(f"{path}: JSON without a slicejax format field (expected a plan)")
    out = {"file": str(path), "format": d["format"], "format_version": d.get("format_version"),
           "bytes": path.stat().st_size}
    out["contents"] = {k: (f"list of {len(v)}" if isinstance(v, list) and len(v) > 8 else v)
                       for k, v in d.items() if k not in ("format", "format_version")}
    return out


def info(path) -> dict:
    """What a slicejax file holds (JSON-able)."""
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{path}: is a directory, expected a slicejax file")
    if not p.is_file():
        raise UserError(f"{path}: no such file")
    with open(p, "rb") as f:
        head = f.read(8)
    if head == b"\x89HDF\r\n\x1a\n":
        return _h5_info(p)
    if head.lstrip()[:1] == b"{":
        return _json_info(p)
    raise UserError(f"{path}: neither HDF5 nor JSON (expected RUN.h5, BRDF.h5, FIT.h5, a journal, "
                    "a study's results.h5 or a plan)")


def _short(v, width: int = 100) -> str:
    s = v if isinstance(v, str) else json.dumps(v, default=str)
    return s if len(s) <= width else s[:width - 3] + "..."


def cmd_info(args) -> int:
    d = info(args.file)
    if args.json:
        print(json.dumps(d, default=str))
        return 0
    print(f"{d['file']}: {d['format']} (version {d['format_version']}), {d['bytes']:,} bytes")
    for k, v in d.get("provenance", {}).items():
        print(f"  {k}: {_short(v)}")
    for k, v in d.get("journal", {}).items():
        print(f"  {k}: {_short(v)}")
    if "study" in d:
        s = d["study"]
        print(f"  cells: {s['cells_done']:,} of {s['cells_total']:,} done"
              + (" (complete)" if s["complete"] else " (partial)"))
    for ds in d.get("datasets", []):
        print(f"  /{ds['name']}: {tuple(ds['shape'])} {ds['dtype']}" + (f" [{ds['units']}]" if "units" in ds else ""))
    for k, v in d.get("contents", {}).items():
        print(f"  {k}: {_short(v)}")
    for k, v in d.get("other_attributes", {}).items():
        print(f"  {k}: {_short(v)}")
    return 0


# --------------------------------------------------------------------------- cache

_UNITS = {"": 1, "k": 1e3, "m": 1e6, "g": 1e9, "t": 1e12}
_AGES = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def parse_size(text: str, option: str = "--max-size") -> int:
    """Bytes from "500M", "5G", "1.5g", "100000" (decimal units)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kmgt]?)b?\s*", str(text).lower())
    if not m:
        raise UserError(f"{option} {text}: expected a size such as 500M or 5G")
    return int(float(m.group(1)) * _UNITS[m.group(2)])


def parse_age(text: str, option: str = "--older-than") -> float:
    """Seconds from "30d", "12h", "90m", "2w", "45s"."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([smhdw])\s*", str(text).lower())
    if not m:
        raise UserError(f"{option} {text}: expected an age such as 30d, 12h or 90m")
    return float(m.group(1)) * _AGES[m.group(2)]


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def _entries(c, namespace):
    out = []
    for e in c.list(namespace):
        try:
            out.append((e, e.path.stat().st_mtime))
        except OSError:  # removed meanwhile
            continue
    return out


def cmd_cache(args) -> int:
    from slicejax.io.cache import cache

    c = cache()
    ns = getattr(args, "namespace", None)
    if args.cache_command == "list":
        entries = _entries(c, ns)
        totals: dict[str, list] = {}
        for e, _ in entries:
            t = totals.setdefault(e.namespace, [0, 0])
            t[0] += 1
            t[1] += e.size
        if args.json:
            print(json.dumps({"root": str(c.root), "namespaces": {k: {"entries": n, "bytes": b}
                                                               for k, (n, b) in sorted(totals.items())},
                              "bytes": sum(b for _, b in totals.values()),
                              **({"entries": [{"namespace": e.namespace, "name": e.name, "bytes": e.size,
                                               "modified": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(t))}
                                              for e, t in entries]} if args.entries else {})}))
            return 0
        print(f"cache {c.root}: {_fmt_bytes(sum(b for _, b in totals.values()))} in "
              f"{sum(n for n, _ in totals.values())} entries")
        for k, (n, b) in sorted(totals.items()):
            print(f"  {k}: {n} entries, {_fmt_bytes(b)}")
        if args.entries:
            for e, t in entries:
                print(f"    {e.namespace}/{e.name}  {_fmt_bytes(e.size)}  "
                      f"{time.strftime('%Y-%m-%d %H:%M', time.localtime(t))}")
        return 0

    if not (args.older_than or args.max_size or args.all):
        raise UserError("clean: give --older-than AGE, --max-size SIZE or --all")
    age = parse_age(args.older_than) if args.older_than else None
    cap = parse_size(args.max_size) if args.max_size else None
    entries = sorted(_entries(c, ns), key=lambda et: -et[1])  # most recently used first
    now = time.time()
    doomed, kept = [], 0
    for e, t in entries:
        if args.all or (age is not None and now - t > age) or (cap is not None and kept + e.size > cap):
            doomed.append(e)
        else:
            kept += e.size
    freed = 0
    if not args.dry_run:
        for e in doomed:
            try:
                e.path.unlink()
                freed += e.size
            except OSError:
                continue
        _remove_empty_folders(c.root)
    else:
        freed = sum(e.size for e in doomed)
    verb = "would delete" if args.dry_run else "deleted"
    if args.json:
        print(json.dumps({"root": str(c.root), "dry_run": bool(args.dry_run), "deleted": len(doomed),
                          "bytes_freed": freed, "bytes_kept": kept}))
    else:
        print(f"cache {c.root}: {verb} {len(doomed)} entries ({_fmt_bytes(freed)}), kept {_fmt_bytes(kept)}")
    return 0


def _remove_empty_folders(root: Path) -> None:
    import os

    for folder, dirs, files in os.walk(root, topdown=False):
        if Path(folder) != root and not dirs and not files:
            try:
                os.rmdir(folder)
            except OSError:
                pass
