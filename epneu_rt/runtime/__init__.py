"""Runtime: the 1 kHz loop (``loop``), its supervisor, online metrics, and systemd
notification (``sdnotify``). Talks to the bench only through the ``hal`` interface and to
the log only through a recorder's ``record``/``record_fault``.
"""
