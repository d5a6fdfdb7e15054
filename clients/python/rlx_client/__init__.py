"""A client for rlx-rs's socket env (and RL-X's): the simulator side of the protocol in envs/PROTOCOL.md.

Standard library only. The training process is the server; this client connects, says what it is
(handshake), then answers every action with the env's step:

    client = RlxClient(port=5555, action_count=1, observation_count=3)
    client.send_observation(first_observation)          # after the handshake and after every episode end
    while True:
        action = client.receive_action()                 # values in [-1, 1]
        ...                                              # step your simulator
        client.send_step(observation, reward, terminated, truncated)
        if terminated or truncated:
            client.send_observation(first_observation_of_the_next_episode)

`binary=True` switches to the length-prefixed binary frames (faster for long observations). `token` is the
shared secret of a server started with RLX_SOCKET_TOKEN (or --socket-token); by default the client reads the same
environment variable. A server that refuses the connection (wrong token, a handshake over its limits, a port that
already has a client) says why, and the next receive raises `RefusedError` with its reason.
"""

import json
import os
import socket
import struct
import time

BINARY_VERSION = 1
TOKEN_VARIABLE = "RLX_SOCKET_TOKEN"
KIND_OBSERVATION, KIND_ACTION, KIND_STEP = 1, 2, 3


class ProtocolError(Exception):
    pass


class RefusedError(ConnectionError):
    """The server refused this client; the message is the server's reason."""


class RlxClient:
    def __init__(self, host="localhost", port=5555, action_count=1, observation_count=1, binary=False,
                 extra_value_names=(), connect_timeout=60.0, token=None):
        self.action_count, self.observation_count = action_count, observation_count
        self.binary, self.extra_value_names = binary, list(extra_value_names)
        # The server may not listen yet (it binds as the training starts): retry until connect_timeout.
        deadline = time.monotonic() + connect_timeout
        while True:
            try:
                self.sock = socket.create_connection((host, port), timeout=connect_timeout)
                # Retrying a port in the ephemeral range that nobody listens on yet can connect the socket
                # to itself (TCP simultaneous open); that is no server, and it would hold the port.
                if self.sock.getsockname() == self.sock.getpeername():
                    self.sock.close()
                    raise ConnectionRefusedError("connected to itself")
                break
            except (ConnectionRefusedError, OSError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.sock.settimeout(None)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buffer = b""
        handshake = {"actionCount": action_count, "observationCount": observation_count}
        if self.extra_value_names:
            handshake["extraValueNames"] = self.extra_value_names
        if binary:
            handshake["binaryVersion"] = BINARY_VERSION
        token = token if token is not None else os.environ.get(TOKEN_VARIABLE)
        if token:
            handshake["token"] = token
        self.sock.sendall(json.dumps(handshake).encode())

    def close(self):
        self.sock.close()

    def _check(self, observation):
        values = [float(v) for v in observation]
        if len(values) != self.observation_count:
            raise ProtocolError(f"observation of {len(values)} values, the handshake said {self.observation_count}")
        return values

    def send_observation(self, observation):
        values = self._check(observation)
        if self.binary:
            self._send_frame(KIND_OBSERVATION, struct.pack(f"<{len(values)}f", *values))
        else:
            self.sock.sendall(json.dumps({"observation": values}, allow_nan=False).encode())

    def send_step(self, observation, reward, terminated, truncated, extra_values=None):
        values = self._check(observation)
        extras = [float(v) for v in (extra_values or [])]
        if self.binary:
            payload = struct.pack(f"<{len(values)}fd2B{len(extras)}f", *values, float(reward), bool(terminated),
                                  bool(truncated), *extras)
            self._send_frame(KIND_STEP, payload)
        else:
            message = {"observation": values, "reward": float(reward), "terminated": bool(terminated),
                       "truncated": bool(truncated)}
            if extras:
                message["extraValueNames"], message["extraValues"] = self.extra_value_names, extras
            self.sock.sendall(json.dumps(message, allow_nan=False).encode())

    def receive_action(self):
        if self.binary and not self._refusal_pending():
            kind, payload = self._receive_frame()
            if kind != KIND_ACTION:
                raise ProtocolError(f"expected an action frame, got kind {kind}")
            return list(struct.unpack(f"<{len(payload) // 4}f", payload))
        message = self._receive_json()
        if "error" in message:
            raise RefusedError(message["error"])
        return [float(v) for v in message["action"]]

    def _refusal_pending(self):
        """A refusal is JSON even in binary mode (it comes before framing starts). An action frame's length
        prefix starts with the bytes `{"e` only for a frame of 6.6 MB or more (1.6M actions, over any server's
        limit), so the first three bytes tell them apart."""
        while len(self.buffer) < 3:
            self._read_more()
        return self.buffer[:3] == b'{"e'

    def _send_frame(self, kind, payload):
        self.sock.sendall(struct.pack("<IB", len(payload) + 1, kind) + payload)

    def _read_more(self):
        chunk = self.sock.recv(65536)
        if not chunk:
            raise ConnectionError("the server closed the connection")
        self.buffer += chunk

    def _receive_frame(self):
        while len(self.buffer) < 4 or len(self.buffer) < 4 + struct.unpack("<I", self.buffer[:4])[0]:
            self._read_more()
        length = struct.unpack("<I", self.buffer[:4])[0]
        kind, payload = self.buffer[4], self.buffer[5:4 + length]
        self.buffer = self.buffer[4 + length:]
        return kind, payload

    def _receive_json(self):
        decoder = json.JSONDecoder()
        while True:
            text = self.buffer.decode(errors="replace").lstrip()
            if text:
                try:
                    value, end = decoder.raw_decode(text)
                    self.buffer = text[end:].encode()
                    return value
                except json.JSONDecodeError:
                    pass  # incomplete: read more
            self._read_more()
