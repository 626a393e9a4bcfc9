"""The zenoh runtime every node stands on: sessions and shared memory (``network``), the
node base with its status and events (``node``, ``status``, ``messages``), the event codes
and node states they speak in (``vocabulary``), the errors the command turns into exit
codes, tying a child to its parent, thread priority, progress lines and the package's
version."""
