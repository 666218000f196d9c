"""A small blocking client of the robot protocol, for the bridges' tests and for bringing a
bridge up by hand (`python -m pacl_bridge.client HOST:PORT` prints its capabilities). pacl's
own client is `src/robot/client.rs`; this one exists so that a bridge can be checked without
pacl."""

import queue
import sys

import grpc

from .protocol import pb, pb_grpc
from .server import MAX_MESSAGE_BYTES, PROTOCOL_VERSION

_CLOSE = object()


def channel(address):
    return grpc.insecure_channel(
        address,
        options=[
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ],
    )


def describe(address, version=PROTOCOL_VERSION, timeout=10.0):
    with channel(address) as ch:
        return pb_grpc.RobotStub(ch).Describe(pb.Hello(protocol_version=version, client="pacl_bridge.client"), timeout=timeout)


class SessionClient:
    """One session: `send` client messages, `recv` server messages (with a timeout)."""

    def __init__(self, address, version=PROTOCOL_VERSION, timeout=30.0):
        self._channel = channel(address)
        self._outbox = queue.Queue()
        self._outbox.put(pb.ClientMessage(hello=pb.Hello(protocol_version=version, client="pacl_bridge.client")))
        self._call = pb_grpc.RobotStub(self._channel).Session(self._requests(), timeout=timeout)
        self._inbox = queue.Queue()
        self._error = None
        import threading

        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.capabilities = self.recv(timeout).capabilities

    def _requests(self):
        while True:
            msg = self._outbox.get()
            if msg is _CLOSE:
                return
            yield msg

    def _read(self):
        try:
            for msg in self._call:
                self._inbox.put(msg)
        except grpc.RpcError as e:
            self._error = e
        self._inbox.put(None)

    def send(self, **kind):
        self._outbox.put(pb.ClientMessage(**kind))

    def recv(self, timeout=10.0):
        """The next server message; raises the stream's `grpc.RpcError` once it has ended in
        error, `EOFError` once it has ended cleanly, `queue.Empty` on a timeout."""
        msg = self._inbox.get(timeout=timeout)
        if msg is None:
            self._inbox.put(None)
            if self._error is not None:
                raise self._error
            raise EOFError("the session ended")
        return msg

    def close(self):
        self._outbox.put(_CLOSE)
        self._call.cancel()
        self._channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def chunk(index, rows, start_time=0.0):
    flat = [float(v) for row in rows for v in row]
    return pb.ActionChunk(index=index, start_time=start_time, steps=len(rows), actions=flat)


if __name__ == "__main__":
    print(describe(sys.argv[1]))
