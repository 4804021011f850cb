"""A loopback emulator of a Universal Robots controller, good enough that unmodified ``ur_rtde``
1.6.5 cannot tell it from a robot, moving the simulated robot of a world.

What it serves, on one 127.0.0.N (ur_rtde's ports are fixed, so one emulator per address):

* RTDE (30004, protocol 2): output recipes streamed at the requested rate (capped at the
  controller cycle), input recipes numbered from 1 per connection, ``IN_USE`` for a register
  another connection already writes, ``NOT_FOUND`` for an unknown name.
* the dashboard server (29999): the commands ur_rtde and an integrator use (``load``, ``play``,
  ``stop``, ``is in remote control``, ``unlock protective stop``, ...).
* the script port (30003): a ``def name():`` ... ``end`` upload starts that program. If it is
  ur_rtde's control script, the emulator runs its register protocol: the main loop on
  ``input_int_register_0`` / ``output_int_register_0`` once per controller cycle, and the
  commands the wocfd driver needs (moveL sync and async with the async-progress word, stopL,
  isSteady, setTcp, getTCPOffset, getActualToolFlangePose, stopScript). Other commands are
  acknowledged and logged as ``not emulated``.
* the External Control URCap: playing a program listed in ``external_control_programs`` makes the
  emulated URCap ask ``urcap_host:urcap_port`` for its script (``request_program``, as the
  URCap does with ur_rtde's ``FLAG_USE_EXT_UR_CAP``) and run it; when that script ends the
  program continues after the node ("control handed back").
* a control channel (``control_port``, default 30100) for tests and the sim cell: JSON lines,
  one request and one reply per line, see :class:`~wocfd.sim.ur.control.UrEmulatorControl` and
  ``docs/ur.md``.

Motions play in wall time divided by ``time_scale`` while the world's clock advances by the full
robot time; ``actual_TCP_pose`` streams the interpolated pose during a move.

The modules: :mod:`.controller` the controller model (no sockets), :mod:`.rtde_wire` the RTDE
wire format, :mod:`.servers` the sockets serving the model, :mod:`.control` the control
channel's client and the emulator in a child process, ``__main__`` the command line
(``python -m wocfd.sim.ur``).
"""
