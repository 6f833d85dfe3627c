"""The whole calibrate job as one importable function (used by ``lcest calibrate`` and the demo)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from lcest.calib.calibrate import CalibrationOptions, CalibrationResult, calibrate
from lcest.calib.reference import load_references

from lcest.geometry import Geometry, load_geometry


def calibrate_logs(
    logs: Sequence[str | os.PathLike[str]],
    geometry: Geometry | str | os.PathLike[str],
    *,
    reference: str | os.PathLike[str] | None = None,
    output: str | os.PathLike[str] | None = None,
    options: CalibrationOptions | None = None,
    read: object | None = None,
    contact: str | None = None,
    urdf_out: str | os.PathLike[str] | None = None,
) -> CalibrationResult:
    """Read ``logs``, calibrate ``geometry`` over them and write the calibrated geometry.

    ``reference``: a reference file; ``output``: where the calibrated geometry goes (atomically;
    None writes nothing); ``read``: an :class:`lcest.estimate.EstimateOptions` (topic, window);
    ``urdf_out``: with joint offsets, the corrected URDF, which the calibrated geometry then uses.
    """
    from lcest.calib.report import calibrated_geometry, corrected_urdf, robot_urdf_path
    from lcest.calib.sessions import load_sessions, offset_joints_for

    from lcest.atomic import atomic_open
    from lcest.geometry import geometry_to_yaml

    geo = geometry if isinstance(geometry, Geometry) else load_geometry(geometry)
    options = options or CalibrationOptions()
    names = [os.fspath(p) for p in logs]
    contacts = None if contact is None else (geo.contact(contact).name,)
    specs = [c for c in geo.contacts if contacts is None or c.name in contacts]
    offset_joints = offset_joints_for(geo, contacts) if options.joint_offsets else ()
    sessions = load_sessions(names, geo, read, offset_joints=offset_joints, contacts=contacts)
    references = (
        load_references(reference, names, [s.name for s in specs],
                        {s.name: s.environment for s in specs})
        if reference is not None
        else []
    )
    result = calibrate(
        specs, sessions, references, options, source=os.fspath(geo.path), joint_names=offset_joints
    )
    robot_spec = None
    if urdf_out is not None:
        offsets = {name: value for name, (value, _) in result.joint_offsets.items()}
        text = corrected_urdf(robot_urdf_path(geo), offsets)
        with atomic_open(urdf_out, "w", encoding="utf-8") as handle:
            handle.write(text)
        robot_spec = str(Path(urdf_out).resolve())
    if output is not None:
        target = Path(output).resolve() if os.fspath(output) != "-" else Path.cwd() / "c.yaml"
        calibrated = calibrated_geometry(
            geo, result, output=target, logs=names,
            references=None if reference is None else os.fspath(reference), robot_spec=robot_spec,
        )
        text = geometry_to_yaml(
            calibrated, target, comment=f"calibrated by lcest calibrate from {geo.path.name}"
        )
        with atomic_open(output, "w") as handle:
            handle.write(text)
    return result
