"""The openpi websocket protocol, client side, without openpi_client (which pins numpy<2).

Wire format as openpi's `WebsocketClientPolicy` / `WebsocketPolicyServer`: on connect the server
sends one binary frame of msgpack metadata; each observation dict goes out as one binary msgpack
frame (numpy arrays as `{__ndarray__, data, dtype, shape}`, openpi's `msgpack_numpy`) and comes
back as one binary frame with `actions`, `policy_timing` and `server_timing`; a text frame is the
server's error message. The IMLE-VLA server speaks it on `--ws-port` (8000), so does any openpi
policy server. IMLE-VLA also reads the optional keys `head`, `flow_steps`, `seed`, `deadline_ms`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np
from websockets.exceptions import WebSocketException
from websockets.sync.client import ClientConnection, connect

from imle_vla_client.errors import PolicyError, StatusCode


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_hook(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """openpi's `msgpack_numpy.packb`."""
    data: bytes = msgpack.packb(obj, default=_pack_default)
    return data


def unpackb(data: bytes) -> Any:
    """openpi's `msgpack_numpy.unpackb`."""
    return msgpack.unpackb(data, object_hook=_unpack_hook)


class WebsocketClientPolicy:
    """openpi's `WebsocketClientPolicy` (same constructor, `infer`, `reset`, metadata).

    Differences: the connection is retried until `connect_timeout_s` (openpi retries forever),
    server errors raise `PolicyError` with the server's text (openpi raises RuntimeError), and
    `sent_bytes` counts what went out.
    """

    def __init__(
        self,
        host: str = "0.0.0.0",
        port: int | None = None,
        api_key: str | None = None,
        *,
        connect_timeout_s: float = 60.0,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        self._uri = host if host.startswith("ws") else f"ws://{host}"
        if port is not None:
            self._uri += f":{port}"
        self._api_key = api_key
        # Keys merged into every observation (IMLE-VLA's `head`, `flow_steps`, ...).
        self.extra = dict(extra or {})
        self.sent_bytes = 0
        self._ws, self._metadata = self._wait_for_server(connect_timeout_s)

    def _wait_for_server(self, timeout_s: float) -> tuple[ClientConnection, dict[str, Any]]:
        headers = {"Authorization": f"Api-Key {self._api_key}"} if self._api_key else None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                conn = connect(
                    self._uri, compression=None, max_size=None, additional_headers=headers
                )
                # The connection lives as long as this policy; entering it says so (websockets
                # >= 17.1 warns about connections that are never entered).
                conn.__enter__()
                break
            except (OSError, WebSocketException) as err:
                if time.monotonic() >= deadline:
                    raise PolicyError(
                        StatusCode.UNAVAILABLE, f"no websocket server at {self._uri}: {err}"
                    ) from err
                time.sleep(0.5)
        first = conn.recv()
        if isinstance(first, str):
            conn.close()
            raise PolicyError(StatusCode.UNAVAILABLE, f"server refused the connection: {first}")
        metadata = unpackb(first)
        return conn, metadata if isinstance(metadata, dict) else {}

    def get_server_metadata(self) -> dict[str, Any]:
        return self._metadata

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        data = packb({**obs, **self.extra})
        self.sent_bytes += len(data)
        try:
            self._ws.send(data)
            response = self._ws.recv()
        except WebSocketException as err:
            raise PolicyError(StatusCode.UNAVAILABLE, f"websocket closed: {err}") from err
        if isinstance(response, str):
            raise PolicyError(StatusCode.UNKNOWN, f"Error in inference server:\n{response}")
        out: dict[str, Any] = unpackb(response)
        return out

    def reset(self) -> None:
        pass

    def close(self) -> None:
        self._ws.close()
