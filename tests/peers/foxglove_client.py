"""A Foxglove WebSocket client, run in its own process: subscribes to every channel, prints what arrives.

    python -m tests.peers.foxglove_client PORT SECONDS

Speaks the protocol itself (text frames for advertise/subscribe; binary data frames:
opcode 1, subscription id u32, log time u64 ns, payload), so that it checks the wire,
not the SDK against itself. Prints one JSON line per channel advertised and per
message (payload in hex), until the server closes or SECONDS pass.
"""

from __future__ import annotations

import json
import struct
import sys
import time

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

MESSAGE_DATA = 0x01


def main() -> None:
    port, seconds = int(sys.argv[1]), float(sys.argv[2])
    deadline = time.monotonic() + seconds
    while True:
        try:
            socket = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    channels: dict[int, dict] = {}
    subscriptions: dict[int, int] = {}
    with socket:
        try:
            while time.monotonic() < deadline:
                frame = socket.recv(timeout=max(0.01, deadline - time.monotonic()))
                if isinstance(frame, str):
                    message = json.loads(frame)
                    if message.get("op") == "advertise":
                        new = []
                        for channel in message["channels"]:
                            channels[channel["id"]] = channel
                            subscriptions[len(subscriptions) + 1] = channel["id"]
                            new.append({"id": len(subscriptions), "channelId": channel["id"]})
                            print(json.dumps({"advertised": channel["topic"], "encoding": channel["encoding"],
                                              "schemaName": channel["schemaName"],
                                              "schemaEncoding": channel.get("schemaEncoding")}), flush=True)
                        socket.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif frame[0] == MESSAGE_DATA:
                    subscription, log_time = struct.unpack_from("<IQ", frame, 1)
                    channel = channels[subscriptions[subscription]]
                    print(json.dumps({"topic": channel["topic"], "log_time": log_time, "payload": frame[13:].hex()}),
                          flush=True)
        except (ConnectionClosed, TimeoutError):
            pass


if __name__ == "__main__":
    main()
