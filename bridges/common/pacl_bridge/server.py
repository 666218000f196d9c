"""The robot protocol's server side, shared by the bridges: a `Robot` served over gRPC.

A bridge implements `Robot` (its capabilities, and `open` for one session) and `Session`
(`reset`, `chunk`, `demonstrate`, `stop`, `close`); this module does the rest, with the
semantics of pacl's own server (`src/robot/wire.rs`):

- a session's first message is a `Hello`; a client of another protocol revision is refused
  with `FAILED_PRECONDITION` and a message naming both revisions; the answer is the robot's
  `Capabilities`; `RESOURCE_EXHAUSTED` when all its sessions are in use;
- every message is at most `MAX_MESSAGE_BYTES` either way (gRPC refuses a larger one; that
  ends its stream, not the server); a chunk has 1 to `MAX_CHUNK_STEPS` actions, finite, a whole
  number of rows;
- a message that decodes but does not fit (a `Refusal` raised by the session, or a bad chunk)
  is answered with an `Error` and the session goes on; one that does not decode ends its own
  stream; garbage on the port closes that connection. None of these stops the server.

A session may send on its own (a watchdog's episode end, async mode's control loop) through
the `send` it is opened with: messages go out in the order they are sent, from any thread. A
`Reset`'s `mode` is the session's to serve (`sync`: a chunk executed as it arrives; `async`:
`realtime.RealtimeEpisode`).
"""

import logging
import math
import queue
import threading
from concurrent import futures

import grpc

from .protocol import pb, pb_grpc

log = logging.getLogger("pacl_bridge")

# pacl's `robot::PROTOCOL_VERSION`, `MAX_MESSAGE_BYTES` and `MAX_CHUNK_STEPS`.
PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 8 << 20
MAX_CHUNK_STEPS = 256


class Refusal(Exception):
    """A request that does not fit the robot: answered with an `Error`, the session goes on."""

    def __init__(self, message, code=pb.ERROR_CODE_INVALID):
        super().__init__(message)
        self.code = code
        self.message = message

    @classmethod
    def unsupported(cls, message):
        return cls(message, pb.ERROR_CODE_UNSUPPORTED)


class Busy(Exception):
    """All of a robot's sessions are in use."""


class Robot:
    """What a bridge serves: its capabilities and its sessions."""

    def capabilities(self):
        """The robot's `pb.Capabilities` (its `protocol_version` is filled in here)."""
        raise NotImplementedError

    def open(self, send):
        """A new `Session` sending through `send(pb.ServerMessage) -> bool` (False: the client
        left). Raises `Busy` when no more sessions can be had."""
        raise NotImplementedError


class Session:
    """One client's session. Each method may raise `Refusal`; none is called concurrently
    with another of the same session."""

    def reset(self, message):
        raise NotImplementedError

    def chunk(self, message):
        raise NotImplementedError

    def demonstrate(self, message):
        raise Refusal.unsupported("this robot has no demonstrator")

    def stop(self, message):
        raise NotImplementedError

    def close(self):
        """The session is over (the client stopped, left, or the stream broke): hold the robot."""


def version_refusal(theirs):
    """The words pacl prints for the same refusal (`wire::version_refusal`)."""
    return (
        f"protocol version {theirs} is not served here: this side speaks pacl.robot.v1 revision "
        f"{PROTOCOL_VERSION}; run a pacl and a robot server of the same protocol revision"
    )


def check_chunk(chunk, dim):
    """The chunk's actions as rows of `dim` values, or a `Refusal` saying why not."""
    steps = chunk.steps
    if steps == 0 or steps > MAX_CHUNK_STEPS:
        raise Refusal(f"a chunk of {steps} steps (1 to {MAX_CHUNK_STEPS})")
    values = list(chunk.actions)
    if len(values) != steps * dim:
        raise Refusal(f"a chunk of {steps} steps with {len(values)} values: this robot's actions have {dim} entries")
    bad = next((v for v in values if not math.isfinite(v)), None)
    if bad is not None:
        raise Refusal(f"an action value {bad}")
    return [values[i * dim : (i + 1) * dim] for i in range(steps)]


def observation(step, timestamp, low_dim, images=(), applied_action=()):
    """A `pb.Observation`; `low_dim` maps keys to sequences of floats, `images` holds
    `(camera, width, height, rgb_bytes)`."""
    out = pb.Observation(timestamp=timestamp, step=step, applied_action=list(applied_action))
    for key, values in low_dim.items():
        out.low_dim[key].values.extend(float(v) for v in values)
    for camera, width, height, rgb in images:
        if len(rgb) != width * height * 3:
            raise ValueError(f"camera `{camera}`: {len(rgb)} bytes for a {width}×{height} RGB8 image")
        out.images.add(camera=camera, width=width, height=height, encoding=pb.IMAGE_ENCODING_RGB8, data=bytes(rgb))
    return out


def message(**kind):
    return pb.ServerMessage(**kind)


def episode_end(last, outcome, labelled_by, reason, held_steps=0, chunks_late=0, chunks_dropped=0):
    """The `EpisodeEnd` after `last`; the counts are async mode's (`realtime`)."""
    return message(
        episode_end=pb.EpisodeEnd(
            last=last,
            outcome=outcome,
            labelled_by=labelled_by,
            reason=reason,
            steps=last.step,
            held_steps=held_steps,
            chunks_late=chunks_late,
            chunks_dropped=chunks_dropped,
        )
    )


def error(refusal):
    return message(error=pb.Error(code=refusal.code, message=refusal.message))


_END = object()


class _Service(pb_grpc.RobotServicer):
    def __init__(self, robot):
        self.robot = robot

    def _capabilities(self):
        caps = pb.Capabilities()
        caps.CopyFrom(self.robot.capabilities())
        caps.protocol_version = PROTOCOL_VERSION
        return caps

    def Describe(self, request, context):
        if request.protocol_version != PROTOCOL_VERSION:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, version_refusal(request.protocol_version))
        return self._capabilities()

    def Session(self, request_iterator, context):
        first = next(request_iterator, None)
        if first is None or first.WhichOneof("kind") != "hello":
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "a session starts with a Hello")
        if first.hello.protocol_version != PROTOCOL_VERSION:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, version_refusal(first.hello.protocol_version))
        log.info("session opened by %r", first.hello.client)
        outbox = queue.Queue()
        gone = threading.Event()

        def send(msg):
            if gone.is_set():
                return False
            outbox.put(msg)
            return True

        try:
            session = self.robot.open(send)
        except Busy as e:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(e))
        closed = threading.Lock()
        done = []

        def close():
            with closed:
                if not done:
                    done.append(True)
                    gone.set()
                    session.close()
                    outbox.put(_END)

        if not context.add_callback(close):
            # The RPC ended before the callback could be registered: it would never run.
            close()
            return
        reader = threading.Thread(target=self._read, args=(request_iterator, session, send, close), daemon=True)
        yield message(capabilities=self._capabilities())
        reader.start()
        try:
            while True:
                try:
                    msg = outbox.get(timeout=0.5)
                except queue.Empty:
                    # Never block a server thread on an RPC that is over (interpreter exit
                    # joins these threads).
                    if not context.is_active():
                        break
                    continue
                if msg is _END:
                    break
                yield msg
        finally:
            close()

    @staticmethod
    def _read(request_iterator, session, send, close):
        try:
            for msg in request_iterator:
                kind = msg.WhichOneof("kind")
                try:
                    if kind == "reset":
                        if msg.reset.mode not in (pb.CONTROL_MODE_SYNC, pb.CONTROL_MODE_ASYNC):
                            raise Refusal(f"control mode {msg.reset.mode}")
                        if msg.reset.blending not in (pb.CHUNK_BLENDING_SWITCH, pb.CHUNK_BLENDING_AVERAGE):
                            raise Refusal(f"chunk blending {msg.reset.blending}")
                        session.reset(msg.reset)
                    elif kind == "chunk":
                        session.chunk(msg.chunk)
                    elif kind == "demonstrate":
                        session.demonstrate(msg.demonstrate)
                    elif kind == "stop":
                        session.stop(msg.stop)
                        break
                    elif kind == "hello":
                        raise Refusal("a second Hello in one session")
                    else:
                        raise Refusal("a message with no content")
                except Refusal as refusal:
                    if not send(error(refusal)):
                        break
        except grpc.RpcError as e:
            # The stream broke: the client went away, or a message did not decode.
            code = e.code() if hasattr(e, "code") else None
            if code == grpc.StatusCode.CANCELLED:
                log.info("the client left the session")
            else:
                log.warning("a session's stream ended in error: %s %s", code, e)
        except Exception:
            log.exception("a session's handler failed; the session ends, the server goes on")
        finally:
            close()


class Server:
    """`robot` served on `host:port` (port 0: a free one, in `port`). `stop()` ends it."""

    def __init__(self, robot, host="127.0.0.1", port=0, workers=8):
        self._server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=workers),
            options=[
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ],
        )
        pb_grpc.add_RobotServicer_to_server(_Service(robot), self._server)
        self.port = self._server.add_insecure_port(f"{host}:{port}")
        if self.port == 0:
            raise OSError(f"cannot listen on {host}:{port}")
        self.host = host
        self._server.start()

    @property
    def address(self):
        return f"{self.host}:{self.port}"

    def wait(self):
        self._server.wait_for_termination()

    def stop(self, grace=1.0):
        self._server.stop(grace).wait()
