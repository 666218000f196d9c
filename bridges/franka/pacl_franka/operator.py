"""The operator at the bridge: keys for stop, labels and "ready", and the keyboard teleoperator.

Keys (one keypress each, read from the bridge's terminal by `TerminalKeys`):

| key | meaning |
|---|---|
| `y` | the episode succeeded: it ends now, `success`, labelled by the operator |
| `n` | it failed: ends now, `failure`, labelled by the operator |
| `u` | ends now, `unknown`, labelled by the operator |
| `x` or space | stop: the arm is held, the episode ends `unknown` (labelled by the operator) |
| Enter | the scene is set up: start the episode (after a reset's prompt) |
| `w s a d q e`, `i k j l o p`, `g` | keyboard teleoperation (see `KeyboardTeleop`) |

`Operator.press` is how keys arrive, from the terminal or from a test.
"""

import os
import sys
import threading

LABELS = {"y": "success", "n": "failure", "u": "unknown"}
STOP_KEYS = {"x", " "}
READY_KEYS = {"\n", "\r"}


class Operator:
    def __init__(self, show=print):
        self._lock = threading.Lock()
        self._label = None
        self._stop = False
        self._ready = threading.Event()
        self.show = show
        self.teleop_listeners = []

    def press(self, key):
        with self._lock:
            if key in LABELS:
                self._label = LABELS[key]
            elif key in STOP_KEYS:
                self._stop = True
        if key in READY_KEYS:
            self._ready.set()
        for listener in self.teleop_listeners:
            listener(key)

    def clear(self):
        """Forget keys pressed before an episode starts."""
        with self._lock:
            self._label = None
            self._stop = False
        self._ready.clear()

    def take(self):
        """`("stop", None)`, `("label", outcome)` or `None`: what the operator asked since the
        last call."""
        with self._lock:
            if self._stop:
                self._stop = False
                self._label = None
                return ("stop", None)
            if self._label is not None:
                label, self._label = self._label, None
                return ("label", label)
        return None

    def wait_ready(self, prompt, cancelled):
        """Shows `prompt` and waits for Enter, or until `cancelled()` (checked every 0.1 s)."""
        self.show(f"[pacl] {prompt} — press Enter when the scene is ready")
        while not self._ready.wait(0.1):
            if cancelled():
                return False
        self._ready.clear()
        return True


class TerminalKeys:
    """Reads single keypresses from the terminal (cbreak mode) into `operator.press`."""

    def __init__(self, operator, stream=None):
        self.operator = operator
        self.stream = stream or sys.stdin
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def _run(self):
        fd = self.stream.fileno()
        restore = None
        if os.isatty(fd):
            import termios
            import tty

            restore = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        try:
            while True:
                key = os.read(fd, 1).decode(errors="ignore")
                if not key:
                    return
                self.operator.press(key.lower())
        finally:
            if restore is not None:
                import termios

                termios.tcsetattr(fd, termios.TCSADRAIN, restore)
