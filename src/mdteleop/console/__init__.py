"""The operator console: a web page showing the delayed remote scene, the force and the
station status, with the browser's pointer as an optional master device.

* :mod:`mdteleop.console.feed`: the bounded, latest-wins channel between the OP's control
  loop and the console server process (a Unix ``SOCK_SEQPACKET`` socket pair, non-blocking
  on the loop's side);
* :mod:`mdteleop.console.server`: the HTTP/WebSocket server (aiohttp) with the per-run
  token, the Origin check, validation and rate limits of what a page sends;
* :mod:`mdteleop.console.local`: ``mdteleop console``, OP (pointer) + TOP (simulated
  world) + delay emulator on one machine, one trial after another;
* ``static/``: the page (the scene on a 2D canvas, the uPlot force plot vendored with its licence).

Architecture and the reasons for it: ``docs/console.md``.
"""
