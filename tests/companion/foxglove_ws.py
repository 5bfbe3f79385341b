"""A minimal Foxglove WebSocket protocol client for the tests (standard library only).

The Foxglove WebSocket protocol (subprotocol ``foxglove.websocket.v1``, renamed ``foxglove.sdk.v1``): the
server sends JSON text frames (``serverInfo``, ``advertise`` with the channels), the client answers
``subscribe`` with its own subscription ids, and the server then sends binary frames: opcode 0x01, u32
subscription id, u64 log time (ns), the message bytes (all little-endian).
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time

#: foxglove-sdk (0.30) speaks foxglove.sdk.v1 (the same protocol as foxglove.websocket.v1 under a new name) and
#: refuses a handshake that offers only the old name; offering both works with old and new servers.
SUBPROTOCOLS = "foxglove.sdk.v1, foxglove.websocket.v1"


class FoxgloveClient:
    def __init__(self, host: str, port: int, timeout: float = 10.0):
        self.sock = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {SUBPROTOCOLS}\r\n\r\n").encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("the server closed the connection during the handshake")
            self.buf += chunk
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        self.handshake = head.decode("latin-1")
        status = self.handshake.split("\r\n", 1)[0]
        if " 101 " not in status + " ":
            raise ConnectionError(f"no websocket upgrade: {status}")
        self.channels: dict[int, dict] = {}  # channel id -> the advertised channel
        self.subscriptions: dict[int, int] = {}  # subscription id -> channel id

    def close(self) -> None:
        try:
            self._send(0x8, struct.pack(">H", 1000))  # a normal closure
        except OSError:
            pass
        try:
            self.sock.close()
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ frames
    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the server closed the connection")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def frame(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next whole message (fragments joined, pings answered)."""
        data, first_op = b"", None
        while True:
            b0, b1 = self._read(2)
            op, fin, n = b0 & 0x0F, b0 & 0x80, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(n)
            if mask:
                payload = bytes(c ^ mask[i % 4] for i, c in enumerate(payload))
            if op == 0x9:  # ping
                self._send(0xA, payload)
                continue
            if op == 0x8:
                raise ConnectionError("the server closed the websocket")
            if op != 0x0:
                first_op = op
            data += payload
            if fin:
                return first_op or op, data

    def _send(self, op: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | op])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(payload)))

    def send_json(self, obj: dict) -> None:
        self._send(0x1, json.dumps(obj).encode())

    # ------------------------------------------------------------ protocol
    def subscribe(self, topics, timeout: float = 10.0) -> dict[str, int]:
        """Wait until every topic is advertised, subscribe to them; topic -> subscription id."""
        want = set(topics)
        end = time.monotonic() + timeout
        while not want <= {c["topic"] for c in self.channels.values()}:
            if time.monotonic() > end:
                raise TimeoutError(f"not advertised within {timeout:g} s: "
                                   f"{sorted(want - {c['topic'] for c in self.channels.values()})}")
            self.sock.settimeout(max(0.1, end - time.monotonic()))
            self.handle(*self.frame())
        subs, ids = [], {}
        for cid, ch in self.channels.items():
            if ch["topic"] in want:
                sid = len(self.subscriptions) + 1
                self.subscriptions[sid] = cid
                subs.append({"id": sid, "channelId": cid})
                ids[ch["topic"]] = sid
        self.send_json({"op": "subscribe", "subscriptions": subs})
        return ids

    def handle(self, op: int, data: bytes):
        """A text frame updates the advertised channels; a binary message data frame is returned as
        (topic, log_time_ns, payload)."""
        if op == 0x1:
            msg = json.loads(data)
            if msg.get("op") == "advertise":
                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch
            elif msg.get("op") == "unadvertise":
                for cid in msg["channelIds"]:
                    self.channels.pop(cid, None)
            return None
        if op == 0x2 and data[:1] == b"\x01":
            sid, log_time = struct.unpack_from("<IQ", data, 1)
            cid = self.subscriptions.get(sid)
            topic = self.channels.get(cid, {}).get("topic") if cid is not None else None
            return topic, log_time, data[13:]
        return None

    def messages(self, timeout: float):
        """Yield (topic, log_time_ns, payload) of subscribed messages until ``timeout`` s have passed."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.sock.settimeout(left)
            try:
                got = self.handle(*self.frame())
            except TimeoutError:
                return
            if got is not None:
                yield got
