"""Live operation on board: MAVLink in, heading (and, on request, calibration) out.

The live loop is the filter engine fed one magnetometer sample at a time
(:meth:`magheading.estimation.engine.Engine.step`); nothing here runs a filter of its own.

Modules
-------
:mod:`.source`
    Links (pymavlink connection strings), autopilot detection from HEARTBEAT, stream-rate
    requests (``MAV_CMD_SET_MESSAGE_INTERVAL``), parameter reads and the undoing of the
    on-board compass calibration; :class:`~.source.Assembler` turns the message stream into
    canonical input rows (one per magnetometer sample).
:mod:`.loop`
    Canonical rows → engine samples (the streaming twin of
    :func:`magheading.estimation.inputs.prepare_inputs`), the health rule, the crash-safe
    estimate log with its saved state, resume, and :func:`~.loop.run_live`.
:mod:`.sink`
    Heading out: ArduPilot ExternalNav (VISION_POSITION_ESTIMATE) or GPS_INPUT yaw, PX4
    ODOMETRY (with TIMESYNC), NMEA 0183 HDG/HDM/HDT; route checks against the parameters.
:mod:`.calibration`
    Compass calibration out on request (PARAM_SET, read-back, rollback file).
:mod:`.replay`
    Any readable log streamed as the MAVLink messages an autopilot would send (a small
    simulated autopilot that also answers parameter reads and commands).
:mod:`.dashboard`
    Read-only local web page (tornado) showing the running estimate.

Safety
------
Nothing is written to the autopilot (parameters, commands other than the stream-rate
requests, which change telemetry rates only and can be disabled) unless a flag asks for it;
the heading goes out only on an explicit route, only while the estimate is healthy and fresh.
See ``docs/live.md``.
"""

from __future__ import annotations

__all__: list[str] = []
