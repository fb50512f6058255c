"""pdlor.control: pure controllers (state in, command out) for the 500 Hz loop.

* :mod:`~pdlor.control.admittance`: variable Cartesian admittance (paper Eq. 6-7)
* :mod:`~pdlor.control.pd_force`: PD force baseline with lateral compliance
* :mod:`~pdlor.control.wrench`: F/T bias, gravity compensation, transport, filter
* :mod:`~pdlor.control.smoothing`: ruckig jerk-limited joint smoothing and braking
* :mod:`~pdlor.control.safety`: limits, latched protective stops, watchdog
* :mod:`~pdlor.control.pipeline`: the whole tick (wrench -> safety -> controller -> IK -> ruckig)

Nothing here holds a simulator, a device or a socket, and nothing sleeps.
"""
