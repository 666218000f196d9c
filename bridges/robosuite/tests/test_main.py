"""`python -m pacl_robosuite`'s own behaviour: `--exit-with-parent` (pacl starts its bridges so)."""

import os
import threading

from pacl_robosuite.__main__ import _stop_with_parent


class FakeServer:
    def __init__(self):
        self.stopped = threading.Event()

    def stop(self, grace):
        self.stopped.set()


def test_a_bridge_stops_once_its_parent_is_gone():
    server = FakeServer()
    # The parent it was started by is not its parent any more (it ended; the bridge was adopted).
    gone = threading.Thread(target=_stop_with_parent, args=(server, os.getppid() + 1, 0.01), daemon=True)
    gone.start()
    assert server.stopped.wait(5), "stopped once the parent changed"

    server = FakeServer()
    alive = threading.Thread(target=_stop_with_parent, args=(server, os.getppid(), 0.01), daemon=True)
    alive.start()
    assert not server.stopped.wait(0.2), "serves while its parent lives"
