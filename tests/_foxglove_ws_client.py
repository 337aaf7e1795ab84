"""A minimal client of Foxglove's WebSocket protocol (``foxglove.websocket.v1`` and its
renamed successor ``foxglove.sdk.v1``, which foxglove-sdk 0.30's server speaks: the same
JSON ops and binary message frames), for the live-view tests. Needs ``websockets``."""
import json
import struct
import time

from websockets.sync.client import connect

SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
OP_MESSAGE_DATA = 0x01


class FoxgloveClient:
    """Connects, collects ``serverInfo`` and the advertised channels (``channels``: topic ->
    {id, topic, encoding, schemaName, schema, schemaEncoding}), subscribes by topic and
    returns decoded messages."""

    def __init__(self, url, timeout_s=10.0):
        self._connection = connect(url, subprotocols=list(SUBPROTOCOLS), proxy=None,
                                   open_timeout=timeout_s, max_size=None, compression=None)
        self.ws = self._connection.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info = None
        self.channels = {}
        self._by_id = {}
        self._subs = {}
        self._next_sub = 1
        self.parameters = None
        self.pending = []
        deadline = time.monotonic() + timeout_s
        while self.server_info is None or not self.channels:
            self._handle(self.ws.recv(timeout=max(0.01, deadline - time.monotonic())))

    def _handle(self, raw):
        if isinstance(raw, bytes):
            if raw[0] != OP_MESSAGE_DATA:
                return None
            sub, log_time = struct.unpack_from("<IQ", raw, 1)
            topic = self._subs.get(sub)
            if topic is None:
                return None
            msg = (topic, log_time, json.loads(raw[13:]))
            return msg
        op = json.loads(raw)
        kind = op.get("op")
        if kind == "serverInfo":
            self.server_info = op
        elif kind == "advertise":
            for ch in op["channels"]:
                self.channels[ch["topic"]] = ch
                self._by_id[ch["id"]] = ch
        elif kind == "parameterValues":
            self.parameters = {p["name"]: p["value"] for p in op["parameters"]}
        return None

    def subscribe(self, topics):
        subs = []
        for topic in topics:
            sid = self._next_sub
            self._next_sub += 1
            self._subs[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def get_parameters(self, names, timeout_s=10.0):
        self.parameters = None
        self.ws.send(json.dumps({"op": "getParameters", "parameterNames": list(names),
                                 "id": "get-%d" % time.monotonic_ns()}))
        deadline = time.monotonic() + timeout_s
        while self.parameters is None:
            m = self._handle(self.ws.recv(timeout=max(0.01, deadline - time.monotonic())))
            if m is not None:
                self.pending.append(m)
        return self.parameters

    def messages(self, timeout_s=10.0, until=None):
        """Receive data messages until ``until(list_so_far)`` is true (default: the first);
        returns [(topic, log_time_ns, message dict), ...]."""
        got = list(self.pending)
        self.pending = []
        deadline = time.monotonic() + timeout_s
        done = until or (lambda msgs: len(msgs) >= 1)
        while not done(got):
            m = self._handle(self.ws.recv(timeout=max(0.01, deadline - time.monotonic())))
            if m is not None:
                got.append(m)
        return got

    def close(self):
        self._connection.__exit__(None, None, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
