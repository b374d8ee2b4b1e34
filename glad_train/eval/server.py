"""``glad-train serve``: the policy behind openpi's websocket protocol, for robots and simulators in other
environments (openpi-client's ``WebsocketClientPolicy`` is the reference client).

On connect the server sends one msgpack message of metadata; each request is one msgpack message (numpy arrays in
openpi's ``msgpack_numpy`` encoding, reproduced here: its package pins numpy < 2) and the answer is one message, or
a text message saying what went wrong (the client raises it). A request holds ``observation/image`` (the
environment's frame as LIBERO renders it: ``policy_image`` rotates, round-trips and resizes it, so a client sends
the raw frame, not openpi's own rotated and padded 224² image), ``prompt``, and optionally ``episode_id`` and
``reset``; the answer is ``{"actions": [1, 7]}``: UniVLA's protocol queries every step and ensembles on the
policy's side, so a client runs with ``replan_steps=1``. Each connection is one episode at a time (its own history,
ensembling buffer and generator), a new one when ``reset`` is true or ``episode_id`` changes.
"""

from __future__ import annotations

import functools
import logging
import threading
import zlib
from typing import Any

import msgpack
import numpy as np

from glad_train.eval.policy import LiberoPolicy

__all__ = ["PolicyServer", "packb", "unpackb"]

log = logging.getLogger("glad_train")


def _pack_array(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in "VOc":
        raise ValueError(f"unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_array(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


packb = functools.partial(msgpack.packb, default=_pack_array)
unpackb = functools.partial(msgpack.unpackb, object_hook=_unpack_array)


class PolicyServer:
    """One policy, one slot of it per connection; ``serve(host, port)`` blocks, ``start`` runs it in a thread."""

    def __init__(self, policy: LiberoPolicy, seed: int) -> None:
        self.policy, self.seed = policy, seed
        self.lock = threading.Lock()  # one policy call at a time: the model and the slots are shared
        self.free: list[int] = []
        self.slots = 0
        self.server: Any = None

    def metadata(self) -> dict[str, Any]:
        export = self.policy.export
        return {"policy": "glad-train UniVLA", "export": str(export.folder), "export_digest": export.digest,
                "action_horizon": 1, "image": "the environment's raw frame (LIBERO's agentview_image)",
                "center_crop": self.policy.center_crop, "latent_reading": self.policy.latent_reading}  # fmt: skip

    def _claim_slot(self) -> int:
        with self.lock:
            if self.free:
                return self.free.pop()
            self.slots += 1
            return self.slots - 1

    def _handle(self, connection: Any) -> None:
        slot, episode, count = self._claim_slot(), None, 0
        try:
            connection.send(packb(self.metadata()))
            for message in connection:
                try:
                    request = unpackb(message)
                    wanted = request.get("episode_id", episode if episode is not None else 0)
                    if request.get("reset") or wanted != episode or count == 0:
                        count += 1
                        episode = wanted
                        seed = zlib.crc32(f"{self.seed}/{slot}/{episode}/{count}".encode())
                        with self.lock:
                            self.policy.start(slot, seed)
                    frame = np.asarray(request["observation/image"])
                    with self.lock:
                        action = self.policy.act([frame], [str(request["prompt"])], slots=[slot])
                    connection.send(packb({"actions": action.astype(np.float64)}))
                except Exception as err:  # the protocol's error answer: text, which the client raises
                    log.warning("serve: a request failed: %s", err)
                    connection.send(f"{type(err).__name__}: {err}")
        finally:
            with self.lock:
                self.free.append(slot)

    def start(self, host: str = "127.0.0.1", port: int = 8000) -> int:
        """Listen (``port`` 0: any free one) in a background thread; returns the port."""
        from websockets.sync.server import serve

        self.server = serve(self._handle, host, port, compression=None, max_size=None)
        threading.Thread(target=self.server.serve_forever, daemon=True, name="policy-server").start()
        return self.server.socket.getsockname()[1]

    def serve(self, host: str, port: int) -> None:
        from websockets.sync.server import serve

        with serve(self._handle, host, port, compression=None, max_size=None) as server:
            log.info("serving %s on ws://%s:%d", self.policy.export.folder, host, port)
            server.serve_forever()

    def stop(self) -> None:
        if self.server is not None:
            self.server.shutdown()
