"""A Foxglove WebSocket client for the tests (protocol v1: ws-protocol docs/spec.md).

Server → client: text `serverInfo`, `advertise` (channels: id, topic, encoding, schemaName,
schema, schemaEncoding); binary 0x01 message data (u32 subscription id, u64 log time ns,
payload), 0x02 time (u64 ns). Client → server: text `subscribe` {subscriptions: [{id,
channelId}]}. foxglove-sdk ≥ 0.30 names the subprotocol `foxglove.sdk.v1` (it answers
HTTP 400 to the older name `foxglove.websocket.v1` alone), so both are offered.
"""

from __future__ import annotations

import base64
import contextlib
import json
import struct
import threading
import time

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.typing import Subprotocol

SUBPROTOCOLS = [Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")]


class FoxgloveClient:
    def __init__(self, url: str) -> None:
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(
            connect(url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=30))
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, str] = {}  # subscription id -> topic
        self.messages: list[tuple[str, int, bytes]] = []
        self.times: list[int] = []
        self._thread: threading.Thread | None = None

    def by_topic(self) -> dict[str, dict]:
        return {c["topic"]: c for c in self.channels.values()}

    def _handle(self, frame) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                for c in msg["channels"]:
                    self.channels[c["id"]] = c
            return
        op = frame[0]
        if op == 0x01:
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            self.messages.append((self.subs[sub], log_time, bytes(frame[13:])))
        elif op == 0x02:
            self.times.append(struct.unpack_from("<Q", frame, 1)[0])

    def wait_for_topics(self, topics, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while not set(topics) <= set(self.by_topic()):
            if time.monotonic() > deadline:
                raise TimeoutError(f"not advertised: {set(topics) - set(self.by_topic())}")
            self._handle(self.ws.recv(timeout=max(0.01, deadline - time.monotonic())))

    def subscribe(self, topics) -> None:
        chans = self.by_topic()
        subs = []
        for topic in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = topic
            subs.append({"id": sid, "channelId": chans[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def collect_in_background(self) -> None:
        def loop() -> None:
            try:
                while True:
                    self._handle(self.ws.recv())
            except ConnectionClosed:
                pass

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def join(self, timeout: float = 60.0) -> None:
        self._thread.join(timeout)
        assert not self._thread.is_alive(), "the server did not close the connection"

    def payloads(self, topic: str) -> list[tuple[int, bytes]]:
        return [(t, p) for tp, t, p in self.messages if tp == topic]

    def protobuf_class(self, topic: str):
        """The message class of a protobuf channel, built from the schema it advertised."""
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        c = self.by_topic()[topic]
        assert c["encoding"] == "protobuf" and c["schemaEncoding"] == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(c["schema"]))
        pool = descriptor_pool.DescriptorPool()
        pending = list(fds.file)
        while pending:  # add files once their dependencies are in
            f = pending.pop(0)
            try:
                pool.Add(f)
            except TypeError:
                pending.append(f)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(c["schemaName"]))

    def close(self) -> None:
        self._stack.close()
