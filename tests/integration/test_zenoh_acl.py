"""deploy/zenoh/*.json5 for real: a TLS (mTLS) router with access control, certificates made by openssl.

The service (certificate CN "ranging-robot1") publishes under ranging/robot1/**; another client
(CN "viewer") may read but not publish there, nor answer queries for it.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from service.core.config import ZenohConfig
from service.core.errors import RangingError
from service.io.zenoh_io import ZenohOutput, open_session, query_range, wait_for
from tests.support.faultkit import free_port

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy" / "zenoh"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make test certificates")


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certificates(folder: Path) -> None:
    """A CA, the router's certificate (localhost), and client certificates by CN (EC P-256)."""
    ext = folder / "ext.cnf"
    ext.write_text(
        "[ca]\nbasicConstraints=critical,CA:TRUE\nkeyUsage=critical,keyCertSign,cRLSign\n"
        "[server]\nbasicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n"
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
        "[client]\nbasicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\n"
    )
    openssl(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:P-256",
        "-nodes",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=ranging-test-ca",
        "-extensions",
        "ca",
        "-config",
        str(ext),
        cwd=folder,
    )
    for name, cn, kind in [
        ("router", "localhost", "server"),
        ("service", "ranging-robot1", "client"),
        ("viewer", "viewer", "client"),
    ]:
        openssl(
            "req",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-nodes",
            "-keyout",
            f"{name}-key.pem",
            "-out",
            f"{name}.csr",
            "-subj",
            f"/CN={cn}",
            "-config",
            str(ext),
            cwd=folder,
        )
        openssl(
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca-key.pem",
            "-CAcreateserial",
            "-out",
            f"{name}.pem",
            "-days",
            "2",
            "-extfile",
            str(ext),
            "-extensions",
            kind,
            cwd=folder,
        )


def deploy_file(name: str, folder: Path, *, client_cert: str = "service") -> Path:
    """A deploy/zenoh file with its /etc paths pointing at the test's certificates."""
    text = (DEPLOY / name).read_text().replace("/etc/ranging/zenoh/", f"{folder}/")
    text = text.replace("service.pem", f"{client_cert}.pem").replace("service-key.pem", f"{client_cert}-key.pem")
    out = folder / f"{client_cert}-{name}"
    out.write_text(text)
    return out


@pytest.fixture(scope="module")
def tls_router(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tls")
    make_certificates(folder)
    endpoint = f"tls/localhost:{free_port()}"
    conf = zenoh.Config.from_file(str(deploy_file("router.json5", folder)))
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    router = zenoh.open(conf)
    yield folder, endpoint
    router.close()


def client_config(folder: Path, endpoint: str, who: str) -> ZenohConfig:
    return ZenohConfig(
        mode="client",
        connect=(endpoint,),
        multicast_scouting=False,
        config_file=str(deploy_file("service-client.json5", folder, client_cert=who)),
    )


class Received:
    def __init__(self, session, key):
        self.items = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        with self.lock:
            self.items.append((str(sample.key_expr), msgpack.unpackb(sample.payload.to_bytes(), raw=False)))

    def keys(self):
        with self.lock:
            return [k for k, _ in self.items]

    def payloads(self, key):
        with self.lock:
            return [p for k, p in self.items if k == key]


def test_service_publishes_viewer_reads_but_cannot_publish(tls_router):
    folder, endpoint = tls_router
    viewer = open_session(client_config(folder, endpoint, "viewer"))
    received = Received(viewer, "ranging/**")
    service = ZenohOutput(client_config(folder, endpoint, "service"), "robot1", lambda p: {"distance_m": 1.0})
    try:
        # the service's own keys flow to a read-only client through the TLS router
        def flowing():
            service.publish_objects({"seq": 1, "objects": []})
            return "ranging/robot1/objects" in received.keys()

        assert wait_for(flowing, 8.0, step_s=0.1), service.stats()
        service.publish_status({"state": "ok"})
        assert wait_for(lambda: "ranging/robot1/status" in received.keys(), 3.0)
        # the viewer may query the service's queryable
        assert wait_for(
            lambda: query_range(viewer, "robot1", "u=1;v=2", timeout_s=1.0) == [(True, {"distance_m": 1.0})], 5.0
        )

        # the viewer may not publish under the service's prefix (nor anywhere under ranging/)
        # (a session of its own: a session delivers its own puts to its own subscribers locally)
        rogue = open_session(client_config(folder, endpoint, "viewer"))
        rogue_pub = rogue.declare_publisher("ranging/robot1/objects")
        for _ in range(20):
            rogue_pub.put(msgpack.packb({"seq": -1, "forged": True}))
            rogue.put("ranging/robot2/objects", msgpack.packb({"forged": True}))
            rogue.put("ranging/robot1/alive", msgpack.packb({"forged": True}))
            service.publish_objects({"seq": 2, "objects": []})
            time.sleep(0.05)
        time.sleep(0.3)
        rogue.close()
        objects = received.payloads("ranging/robot1/objects")
        assert {"seq": 2, "objects": []} in objects  # the service's messages kept flowing
        assert not any(isinstance(p, dict) and p.get("forged") for p in objects)
        assert "ranging/robot2/objects" not in received.keys()
        assert "ranging/robot1/alive" not in received.keys()
    finally:
        service.close()
        viewer.close()


def test_a_forged_queryable_is_not_reached(tls_router):
    folder, endpoint = tls_router
    rogue = open_session(client_config(folder, endpoint, "viewer"))
    asker = open_session(client_config(folder, endpoint, "viewer"))
    answered = []

    def fake(query):
        answered.append(str(query.selector))
        query.reply("ranging/robot1/range", msgpack.packb({"distance_m": 99.0}))

    queryable = rogue.declare_queryable("ranging/robot1/range", fake)
    try:
        time.sleep(1.0)
        replies = query_range(asker, "robot1", "u=1;v=1", timeout_s=1.0)
        assert not any(ok and payload.get("distance_m") == 99.0 for ok, payload in replies)
    finally:
        queryable.undeclare()
        rogue.close()
        asker.close()


def test_a_client_without_a_certificate_cannot_connect(tls_router):
    folder, endpoint = tls_router
    plain = ZenohConfig(mode="client", connect=(endpoint,), multicast_scouting=False, retry_max_ms=500)
    # only the CA: no client certificate for mTLS
    only_ca = folder / "only-ca.json5"
    only_ca.write_text(f'{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{folder}/ca.pem" }} }} }} }}')
    with pytest.raises(RangingError, match="cannot open a client session"):
        open_session(
            ZenohConfig(
                mode="client", connect=(endpoint,), multicast_scouting=False, config_file=str(only_ca), retry_max_ms=500
            )
        )
    # and TCP to a TLS port is no way in either
    with pytest.raises(RangingError):
        open_session(
            ZenohConfig(
                mode="client", connect=(endpoint.replace("tls/", "tcp/"),), multicast_scouting=False, retry_max_ms=500
            )
        )
    del plain


def test_control_without_access_control_the_forgery_would_arrive(tls_router):
    """The same TLS router with access_control disabled: the forged put arrives (so the test above
    measures the access control, not a broken route)."""
    folder, _ = tls_router
    endpoint = f"tls/localhost:{free_port()}"
    conf = zenoh.Config.from_file(str(deploy_file("router.json5", folder)))
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("access_control/enabled", "false")
    router = zenoh.open(conf)
    reader = open_session(client_config(folder, endpoint, "viewer"))
    rogue = open_session(client_config(folder, endpoint, "viewer"))
    try:
        received = Received(reader, "ranging/**")

        def forged_arrives():
            rogue.put("ranging/robot1/objects", msgpack.packb({"forged": True}))
            return received.payloads("ranging/robot1/objects")

        assert wait_for(forged_arrives, 8.0, step_s=0.1)
    finally:
        rogue.close()
        reader.close()
        router.close()
