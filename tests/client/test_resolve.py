"""The development resolver override (``--resolve host:port:address``): a discovered node under
its organization's domain is reached on loopback, with its real Host header and its real TLS
name; anything but a loopback address is refused."""

from __future__ import annotations

import asyncio
import datetime as dt
import ssl

import httpx
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from openflame.client.config import ConfigError, config_from_dict
from openflame.client.policy import Policy
from openflame.common.resolve import ResolveError, async_client, client, is_overridden, parse_resolve
from openflame.protocol.keys import KeySet, SigningKey
from openflame.testbed.peers import HttpServer

HOST = "vps.lab.example"


def echo_host(handler, _body):
    return 200, "text/plain", handler.headers.get("Host", "").encode()


@pytest.fixture
def server():
    s = HttpServer({("GET", "/"): echo_host})
    yield s
    s.close()


def test_a_name_reaches_the_loopback_server_with_its_own_host_header(server):
    overrides = parse_resolve([f"{HOST}:{server.port}:127.0.0.1"])
    with client(overrides, timeout=5) as http:
        r = http.get(f"http://{HOST}:{server.port}/v1/health")
    assert r.status_code == 200 and r.text == f"{HOST}:{server.port}"
    # Without the override the name does not resolve here (.example is reserved): the override did it.
    with pytest.raises(httpx.HTTPError), httpx.Client(timeout=5) as plain:
        plain.get(f"http://{HOST}:{server.port}/")
    # Another port of the same host is not overridden.
    assert not is_overridden(f"http://{HOST}:{server.port + 1}/", overrides)


@pytest.mark.parametrize(
    ("entry", "why"),
    [
        (f"{HOST}:443:93.184.216.34", "only loopback"),
        (f"{HOST}:443:10.0.0.7", "only loopback"),
        (f"{HOST}:443:169.254.169.254", "only loopback"),
        (f"{HOST}:443:example.org", "not an IP address"),
        (f"{HOST}:https:127.0.0.1", "expected host:port:address"),
        (f"{HOST}:99999:127.0.0.1", "port out of range"),
    ],
)
def test_anything_but_loopback_is_refused(entry, why):
    with pytest.raises(ResolveError, match=why):
        parse_resolve([entry])


def test_ipv6_loopback_and_the_client_config():
    assert parse_resolve([f"{HOST}:443:[::1]"]) == {(HOST, 443): "::1"}
    ks = KeySet()
    ks.add(SigningKey.generate().public_key)
    keys = ks.to_dict()
    base = {"registries": [{"apex": "vps.example.org", "keys": keys, "url": "https://registry.example.org"}]}
    with pytest.raises(ConfigError, match="only loopback"):
        config_from_dict({**base, "resolve": [f"{HOST}:443:10.1.2.3"]})


def test_an_overridden_http_endpoint_counts_as_loopback_for_https_only():
    p = Policy()
    assert p.check("lab", "lab.example", HOST, "http") is not None  # plain http elsewhere: dropped
    assert p.check("lab", "lab.example", HOST, "http", on_loopback=True) is None


def _cert_for(name: str, tmp_path):
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(name)]), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return cert_path, key_path


def test_tls_checks_the_real_name_not_the_loopback_address(server, tmp_path):
    cert, key = _cert_for(HOST, tmp_path)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(cert, key)
    server.server.socket = ctx.wrap_socket(server.server.socket, server_side=True)
    trust = ssl.create_default_context(cafile=str(cert))
    overrides = parse_resolve([f"{HOST}:{server.port}:127.0.0.1"])
    with client(overrides, timeout=5, verify=trust) as http:
        r = http.get(f"https://{HOST}:{server.port}/")
    assert r.status_code == 200 and r.text == f"{HOST}:{server.port}"
    # The certificate names HOST: a request to another name on the same address must fail the check.
    other = parse_resolve([f"other.example:{server.port}:127.0.0.1"])
    with pytest.raises(httpx.ConnectError), client(other, timeout=5, verify=trust) as http:
        http.get(f"https://other.example:{server.port}/")


def test_the_async_client_applies_it_too(server):
    overrides = parse_resolve([f"{HOST}:{server.port}:127.0.0.1"])

    async def go() -> str:
        async with async_client(overrides, timeout=5) as http:
            return (await http.get(f"http://{HOST}:{server.port}/")).text

    assert asyncio.run(go()) == f"{HOST}:{server.port}"
