"""The live monitor (`rths monitor`): a web page on 127.0.0.1 fed by a running controller.

The loop side is :mod:`controller.monitor.publisher` (a non-blocking UDP datagram ~25 times a second);
the monitor process is :mod:`controller.monitor.server` (HTTP + the page) over a live feed
(:mod:`controller.monitor.live`) or a finished run folder (:mod:`controller.monitor.replay`).
The two processes find each other through :mod:`controller.monitor.channel`.
"""
