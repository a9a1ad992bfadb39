"""An independent implementation of the frame stream (schemas/frame-stream.md), for
tests that feed the agent frames the rig would never send."""

import socket
import struct

MAGIC = b"LRFS"
VERSION = 1


def envelope(kind, body, version=VERSION, magic=MAGIC):
    return magic + struct.pack("<BBHI", version, kind, 0, len(body)) + body


def frame(sequence, capture_time_us, width, height, pixels, pixel_format=1, barrier=0xFFFF, stride=None):
    channels = {0: 0, 1: 1, 2: 3}[pixel_format]
    stride = width * channels if stride is None else stride
    header = struct.pack("<QQHBBIIIII", sequence, capture_time_us, barrier, pixel_format, 0, width, height, stride, 0, 0)
    return envelope(1, header + pixels)


def end(reason=0, text=b"done"):
    return envelope(3, bytes([reason]) + text)


class Server:
    """Listens on 127.0.0.1:0; `accept` waits for the agent."""

    def __init__(self):
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(1)
        self.listener.settimeout(15)
        self.port = self.listener.getsockname()[1]
        self.conn = None
        self.buffer = b""

    @property
    def uri(self):
        return f"tcp://127.0.0.1:{self.port}"

    def accept(self):
        self.conn, _ = self.listener.accept()
        self.conn.settimeout(10)

    def send(self, data):
        self.conn.sendall(data)

    def answer(self):
        """Reads one ANSWER: (sequence, last MAVLink sequence or None, detected)."""
        while len(self.buffer) < 12 + 16:
            chunk = self.conn.recv(4096)
            if not chunk:
                return None
            self.buffer += chunk
        magic, version, kind, _, length = struct.unpack("<4sBBHI", self.buffer[:12])
        assert magic == MAGIC and version == VERSION and kind == 2 and length == 16, self.buffer[:12]
        seq, last, flags, _ = struct.unpack("<QHHI", self.buffer[12:28])
        self.buffer = self.buffer[28:]
        return seq, (None if last == 0xFFFF else last), bool(flags & 1)

    def close(self):
        for s in (self.conn, self.listener):
            if s is not None:
                s.close()
