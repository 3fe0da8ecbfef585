"""The parameter gateway of ``soul-ao up``: a long-lived, already discovered client for short-lived calls.

A ``soul-ao param`` call is a new process, whose new DDS participant each node must first discover
(0.1 to 3 s, measured; see :mod:`soul_ao.nodes.param_client` for why). :class:`ParamHub` holds the
clients of several nodes on one participant that stays up; :class:`ParamGateway` serves requests
from it over a Unix socket (:func:`gateway_path`, one per user, namespace and domain), and
:func:`ask_gateway` is the call ``soul-ao param`` makes first.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

from soul_ao.errors import ParameterError
from soul_ao.nodes.param_client import SERVICE_TIMEOUT_S, ParamClient, Participant

#: Protocol version of the gateway's requests (one JSON object per connection, one answer back).
GATEWAY_PROTOCOL = 1


def effective_domain_id(domain_id: int | None = None) -> int:
    """``domain_id``, else ROS_DOMAIN_ID, else 0 (what rcl uses)."""
    if domain_id is not None:
        return int(domain_id)
    try:
        return int(os.environ.get("ROS_DOMAIN_ID", "") or 0)
    except ValueError:
        return 0


def gateway_path(namespace: str = "/soul", domain_id: int | None = None) -> Path:
    """The Unix socket of the gateway of ``soul-ao up`` for this namespace and domain (one per user)."""
    import tempfile

    base = Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()) / f"soul_ao-{os.getuid()}"
    ns = namespace.strip("/").replace("/", "_") or "root"
    return base / f"param-d{effective_domain_id(domain_id)}-{ns}.sock"


class ParamHub:
    """Parameter clients of several nodes on one long-lived :class:`Participant` of this process.

    A new participant must first be discovered by each node (0.1 to 3 s, measured); a hub is
    discovered once and then answers in ~10 ms a request. Used by :class:`ParamGateway` (``soul-ao
    param`` through ``soul-ao up``) and the live view (Foxglove's parameter panel). Calls are
    serialised by :attr:`lock` (one executor).

    Args:
        namespace, domain_id: the graph's.
        nodes: node names to make clients for at once (their discovery then runs during start-up).
        name: the participant's ROS node name.
    """

    def __init__(self, *, namespace: str = "/soul", domain_id: int | None = None, nodes: Sequence[str] = (),
                 name: str = "soul_ao_param_hub") -> None:
        import threading

        self.namespace, self.domain_id = namespace, domain_id
        self.participant = Participant(name, domain_id, namespace)
        self._clients: dict[str, ParamClient] = {}
        self.lock = threading.Lock()
        for node in nodes:
            self.client(node)

    def target(self, node: str) -> str:
        """The fully qualified name of ``node`` (absolute, or relative to the namespace)."""
        return node if node.startswith("/") else f"{self.namespace.rstrip('/')}/{node}"

    def client(self, node: str, timeout_s: float = SERVICE_TIMEOUT_S) -> ParamClient:
        """The client of ``node`` (made once), with what it learnt of the node forgotten."""
        target = self.target(node)
        if target not in self._clients:
            self._clients[target] = ParamClient(target, namespace=self.namespace, shared=self.participant)
        client = self._clients[target]
        client.timeout_s = timeout_s
        client.forget()
        return client

    def close(self) -> None:
        for client in self._clients.values():
            client.close()
        self.participant.close()


class ParamGateway:
    """Parameter requests served from a process that stays up (``soul-ao up``), over a Unix socket.

    A ``soul-ao param`` call is a new process: a new DDS participant that must first be discovered
    by the node (0.1 to 3 s here, measured; more on a busy machine) for a request answered in ~10 ms.
    ``soul-ao up`` runs this gateway: one participant, discovered once, with clients of every node of
    its graph; ``soul-ao param`` asks it first (:func:`ask_gateway`) and talks DDS itself only where no
    gateway runs. The socket lives in a folder only its user can enter.

    Args:
        handler: ``handler(client, request, out, err) -> exit code``, the CLI's logic
            (:func:`soul_ao.commands.param.run_request`).
        namespace, domain_id: the graph's.
        nodes: node names to make clients for at once (their discovery then runs during start-up).
    """

    def __init__(self, handler: Any, *, namespace: str = "/soul", domain_id: int | None = None,
                 nodes: Sequence[str] = ()) -> None:
        import socket
        import threading

        self.handler, self.namespace, self.domain_id = handler, namespace, domain_id
        self.hub = ParamHub(namespace=namespace, domain_id=domain_id, nodes=nodes, name="soul_ao_param_gateway")
        self.path = gateway_path(namespace, domain_id)
        self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(self.path.parent, 0o700)
        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()                      # a socket left by a killed run
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._server.bind(str(self.path))
        self._inode = self.path.stat().st_ino            # ours: a later up in the same domain may replace it
        self._server.listen(4)
        self._closed = False
        self._thread = threading.Thread(target=self._serve, name="param-gateway", daemon=True)
        self._thread.start()

    def client(self, node: str, timeout_s: float = SERVICE_TIMEOUT_S) -> ParamClient:
        return self.hub.client(node, timeout_s)

    def _serve(self) -> None:
        while not self._closed:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            with conn:
                try:
                    conn.settimeout(5.0)
                    data = b""
                    while not data.endswith(b"\n"):
                        chunk = conn.recv(65536)
                        if not chunk:
                            break
                        data += chunk
                    answer = self.answer(json.loads(data.decode()))
                    conn.settimeout(None)
                    conn.sendall((json.dumps(answer) + "\n").encode())
                except (OSError, ValueError):
                    continue

    def answer(self, request: dict[str, Any]) -> dict[str, Any]:
        """Run one request; ``{"rc", "out", "err"}`` as the CLI would have printed them."""
        import io

        out, err = io.StringIO(), io.StringIO()
        if request.get("protocol") != GATEWAY_PROTOCOL:
            return {"rc": 2, "out": "", "err": f"soul-ao param: error: gateway protocol {GATEWAY_PROTOCOL}, "
                                               f"request {request.get('protocol')!r}\n"}
        with self.hub.lock:
            try:
                client = self.client(str(request["node"]), float(request.get("timeout", SERVICE_TIMEOUT_S)))
                rc = int(self.handler(client, request, out, err))
            except ParameterError as error:
                err.write(f"soul-ao param: error: {error}\n")
                rc = 2
            except Exception as error:  # noqa: BLE001 - the gateway must answer and live on
                err.write(f"soul-ao param: error: the gateway of soul-ao up failed: {type(error).__name__}: {error}\n")
                rc = 2
        return {"rc": rc, "out": out.getvalue(), "err": err.getvalue()}

    def close(self) -> None:
        self._closed = True
        try:
            self._server.close()
        finally:
            try:
                if self.path.stat().st_ino == self._inode:
                    self.path.unlink()
            except OSError:
                pass
            self._thread.join(timeout=2)
            self.hub.close()

    def __enter__(self) -> "ParamGateway":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def ask_gateway(request: dict[str, Any], *, namespace: str = "/soul", domain_id: int | None = None,
                timeout_s: float = SERVICE_TIMEOUT_S) -> dict[str, Any] | None:
    """The answer of the gateway of a running ``soul-ao up``, or None where none listens."""
    import socket

    path = gateway_path(namespace, domain_id)
    if not path.exists():
        return None
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(timeout_s + 5.0)
        try:
            sock.connect(str(path))
        except OSError:
            return None                             # a stale socket: nobody listens
        # Connected: from here a failure is reported, never retried directly (a set would run twice).
        try:
            sock.sendall((json.dumps({"protocol": GATEWAY_PROTOCOL, **request}) + "\n").encode())
            data = b""
            while True:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                data += chunk
            return json.loads(data.decode())
        except (OSError, ValueError) as err:
            return {"rc": 2, "out": "", "err": f"soul-ao param: error: no answer from the gateway of soul-ao up "
                                               f"({path}): {err}; try again with --direct\n"}
    finally:
        sock.close()
