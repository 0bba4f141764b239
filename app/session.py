"""Saved dashboard sessions: what is loaded and how each data set is fitted, as JSON (no Panel).

:func:`session_json` writes the session of a :class:`~app.store.DataStore`: its data sets
(by served-file key and name), each signal's :class:`~app.state.FitSettings` (window,
model, fit target, radius, translational reference), the data set shown, the selected
voxel, the log-y switch and the picked file. :func:`load_session` reads such a file back
into a store: it loads the served files not loaded yet (under their saved names), then
applies the settings, so the same view comes back. Data sets that were uploaded or
computed in the page (simulated cases, DEM averages) have no served file to reload: they
are listed in the message, and their settings are applied if a data set of that name is
loaded. A file that is not a session, or that names what this server does not serve,
is refused with one line naming the field, and nothing is changed.
"""

from __future__ import annotations

import json
from typing import Any

from granmri_core.errors import InputError

from .state import FIT_ON, FIT_PARAMETERS, MODELS, NO_REFERENCE

__all__ = ["SESSION_KIND", "SESSION_VERSION", "session_document", "session_json",
           "load_session"]

SESSION_KIND = "granmri_dashboard_session"
SESSION_VERSION = 1
_MAX_BYTES = 4 * 2**20


def session_document(store) -> dict[str, Any]:
    """The session of ``store`` as a JSON-ready dict (see the module)."""
    st = store.state
    datasets = []
    for name, ds in store.datasets.items():
        served = ds.path is not None and ds.key in store.catalog.keys() \
            and store._already_loaded(ds.key) is ds
        datasets.append({"name": name, "kind": ds.kind, "role": ds.role, "scene": ds.scene,
                         "file": ds.key if served else None,
                         "from": "served file" if served else (ds.key or "computed")})
    fits = {name: {k: (float(v) if isinstance(v, float) else v)
                   for k, v in fit.values().items()}
            for name, fit in st.fits.items()}
    return {"granmri_kind": SESSION_KIND, "schema_version": SESSION_VERSION,
            "file": st.file, "dataset": st.dataset, "voxel": int(st.voxel),
            "log_y": bool(st.log_y), "datasets": datasets, "fits": fits}


def session_json(store) -> bytes:
    """:func:`session_document` as UTF-8 JSON bytes (the download)."""
    return (json.dumps(session_document(store), indent=2, ensure_ascii=False) + "\n").encode()


def load_session(store, data: bytes | str, source: str = "session file") -> list[str]:
    """Restore a saved session into ``store``; returns the names of the data sets that
    could not be reloaded (uploaded or computed ones).

    Raises
    ------
    InputError
        Not JSON, not a session of this version, a malformed field, a served file this
        server does not serve, or a setting outside its choices: one line naming it.
        Everything is checked before anything is loaded.
    """
    doc = _parse(data, source)
    wanted = [d for d in doc["datasets"] if d.get("file")]
    keys = set(store.catalog.keys())
    for d in wanted:
        if d["file"] not in keys:
            raise InputError("session datasets.file", d["file"],
                             "a file this dashboard serves (see the file picker)",
                             source=source)
    for name, values in doc["fits"].items():
        _check_fit(name, values, source)
    skipped = [d["name"] for d in doc["datasets"] if not d.get("file")
               and d["name"] not in store.datasets]
    with store.batch():
        for d in wanted:
            ds = store.load_file(d["file"])
            if ds is None:
                raise InputError("session datasets.file", d["file"],
                                 f"a readable file ({store.state.error})", source=source)
            if ds.name != d["name"] and d["name"] not in store.datasets:
                store.rename(ds.name, d["name"])
        for name, values in doc["fits"].items():
            fit = store.state.fits.get(name)
            if fit is None:
                continue
            values = dict(values)
            ref = values.get("translational", NO_REFERENCE)
            if ref not in fit.param.translational.objects:
                values["translational"] = NO_REFERENCE
                skipped.append(f"{name}'s reference {ref}")
            lo, hi = fit.param.p_max.bounds
            values["p_max"] = min(max(float(values["p_max"]), lo), hi)
            fit.param.update(**values)
        st = store.state
        if doc["dataset"] in st.fits:
            st.dataset = doc["dataset"]
        lo, hi = st.param.voxel.bounds
        st.param.update(voxel=min(max(int(doc["voxel"]), lo), hi), log_y=bool(doc["log_y"]))
        if doc.get("file") in keys:
            st.file = doc["file"]
    return skipped


def _parse(data: bytes | str, source: str) -> dict[str, Any]:
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    if len(raw) > _MAX_BYTES:
        raise InputError("session size", f"{len(raw)} bytes", f"at most {_MAX_BYTES} bytes",
                         source=source)
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError("session file", f"not JSON ({err.__class__.__name__})",
                         "a session saved by the dashboard (Session JSON)",
                         source=source) from None
    if not isinstance(doc, dict) or doc.get("granmri_kind") != SESSION_KIND:
        kind = doc.get("granmri_kind") if isinstance(doc, dict) else type(doc).__name__
        raise InputError("session granmri_kind", kind, f"'{SESSION_KIND}'", source=source)
    if doc.get("schema_version") != SESSION_VERSION:
        raise InputError("session schema_version", doc.get("schema_version"),
                         str(SESSION_VERSION), source=source)
    datasets, fits = doc.get("datasets"), doc.get("fits")
    if not isinstance(datasets, list) or not all(
            isinstance(d, dict) and isinstance(d.get("name"), str)
            and (d.get("file") is None or isinstance(d.get("file"), str)) for d in datasets):
        raise InputError("session datasets", _short(datasets),
                         "a list of {name, file} records", source=source)
    if not isinstance(fits, dict) or not all(isinstance(v, dict) for v in fits.values()):
        raise InputError("session fits", _short(fits), "data set name -> settings",
                         source=source)
    voxel = doc.get("voxel")
    if not isinstance(voxel, int) or isinstance(voxel, bool) or voxel < 0:
        raise InputError("session voxel", voxel, "a voxel index >= 0", source=source)
    if not isinstance(doc.get("log_y"), bool):
        raise InputError("session log_y", doc.get("log_y"), "true or false", source=source)
    return doc


def _check_fit(name: str, values: dict, source: str) -> None:
    missing = [k for k in FIT_PARAMETERS if k not in values]
    extra = [k for k in values if k not in FIT_PARAMETERS]
    if missing or extra:
        raise InputError(f"session fits[{name!r}]", ", ".join(missing or extra),
                         "the settings " + ", ".join(FIT_PARAMETERS), source=source)
    checks = (("model", values["model"] in MODELS, "one of " + ", ".join(MODELS)),
              ("fit_on", values["fit_on"] in FIT_ON, "one of " + ", ".join(FIT_ON)),
              ("auto_window", isinstance(values["auto_window"], bool), "true or false"),
              ("p_max", _number(values["p_max"]) and values["p_max"] > 0, "a window > 0 s/m"),
              ("radius_mm", _number(values["radius_mm"]) and 0 < values["radius_mm"] <= 10,
               "a radius in (0, 10] mm"),
              ("translational", isinstance(values["translational"], str),
               "a data set name or 'none'"))
    for key, ok, expected in checks:
        if not ok:
            raise InputError(f"session fits[{name!r}].{key}", values[key], expected,
                             source=source)


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) \
        and value == value and abs(value) != float("inf")


def _short(value) -> str:
    return json.dumps(value, default=str)[:60]
