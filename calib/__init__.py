"""Joint refinement of link geometry and contact points over many logs (``lcest calibrate``).

Entry points: :func:`lcest.calib.run.calibrate_logs` (logs on disk to a calibrated geometry file)
and :func:`lcest.calib.calibrate.calibrate` (link poses already computed).  See
:mod:`lcest.calib.calibrate` for the method and :mod:`lcest.calib.identifiability` for how
undetermined combinations are found and held.
"""
