"""Cameras: `read()` gives one RGB8 frame of `width × height` (bytes, row-major, top row
first), what the protocol's `IMAGE_ENCODING_RGB8` carries.

The device libraries are optional imports, loaded only when a camera of that kind is opened:
`pyrealsense2` for an Intel RealSense (by serial number), `cv2` (opencv-python) for any V4L2
camera (by index or /dev/video path). Neither is needed for the tests or a bridge without cameras.
"""


class Camera:
    name: str
    width: int
    height: int

    def read(self):
        raise NotImplementedError

    def close(self):
        pass


class RealSenseCamera(Camera):
    def __init__(self, name, serial, width, height, fps=30):
        import pyrealsense2 as rs  # optional: pip install pyrealsense2

        self.name, self.width, self.height = name, width, height
        self._rs = rs
        self._pipeline = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self._pipeline.start(config)

    def read(self):
        frames = self._pipeline.wait_for_frames(timeout_ms=1000)
        color = frames.get_color_frame()
        if not color:
            raise RuntimeError(f"camera `{self.name}` gave no colour frame")
        return bytes(color.get_data())

    def close(self):
        self._pipeline.stop()


class OpenCvCamera(Camera):
    def __init__(self, name, device, width, height):
        import cv2  # optional: pip install opencv-python-headless

        self.name, self.width, self.height = name, width, height
        self._cv2 = cv2
        self._capture = cv2.VideoCapture(int(device) if str(device).isdigit() else device, cv2.CAP_V4L2)
        if not self._capture.isOpened():
            raise RuntimeError(f"camera `{name}`: cannot open V4L2 device {device}")
        self._capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)

    def read(self):
        ok, frame = self._capture.read()
        if not ok:
            raise RuntimeError(f"camera `{self.name}` gave no frame")
        if frame.shape[1] != self.width or frame.shape[0] != self.height:
            frame = self._cv2.resize(frame, (self.width, self.height), interpolation=self._cv2.INTER_AREA)
        return self._cv2.cvtColor(frame, self._cv2.COLOR_BGR2RGB).tobytes()

    def close(self):
        self._capture.release()


def open_camera(spec):
    """A camera from `NAME=KIND:DEVICE:WIDTHxHEIGHT`, KIND `realsense` (DEVICE a serial number,
    or empty for the only one) or `v4l2` (DEVICE an index or a /dev/video path)."""
    try:
        name, rest = spec.split("=", 1)
        kind, device, size = rest.split(":")
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise ValueError(f"camera `{spec}`: expected NAME=realsense|v4l2:DEVICE:WIDTHxHEIGHT") from None
    if kind == "realsense":
        return RealSenseCamera(name, device, width, height)
    if kind == "v4l2":
        return OpenCvCamera(name, device, width, height)
    raise ValueError(f"camera `{spec}`: unknown kind `{kind}` (realsense or v4l2)")
