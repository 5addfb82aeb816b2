"""Modbus/TCP Security on the soft-PLC: TLS with client certificates, and roles from them."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import ssl
import struct
import subprocess
import sys
from collections.abc import Iterator, MutableMapping
from pathlib import Path
from typing import Any

import pytest
import structlog

from hmi_client.config import PlcConnection
from hmi_client.errors import PlcError, RequestRefused
from hmi_client.tags import TagClient
from labcore import config as labconfig
from labcore.tls import TLS_PORT, client_context, server_context
from plc_emulator.config import EmulatorConfig
from plc_emulator.roles import Role, der_utf8, needs, refusal, role_of
from tests.pki import CertificateAuthority, Pem
from tests.pki import der_utf8 as encode_utf8


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("pki")
    ca = CertificateAuthority(d / "ca")
    other = CertificateAuthority(d / "other", "some other CA")
    return {
        "ca": ca.pem.cert,
        "plc": ca.issue("plc", server=True),
        **{role: ca.issue(f"{role}-1", role=role) for role in ("viewer", "operator", "engineer")},
        "no_role": ca.issue("no-role-1"),
        "odd_role": ca.issue("odd-role-1", role="superuser"),
        "bad_der": ca.issue("bad-der-1", role=b"\x04\x03abc"),  # an OCTET STRING, not UTF8
        "foreign": other.issue("engineer-elsewhere", role="engineer"),
    }


@pytest.fixture
def tls_plc(start_plc: Any, pki: dict[str, Any]) -> Any:
    plc: Pem = pki["plc"]
    return start_plc(speed=20.0, tls_cert=plc.cert, tls_key=plc.key, tls_ca=pki["ca"])


def conn(port: int, pki: dict[str, Any], who: str) -> PlcConnection:
    pem: Pem = pki[who]
    return PlcConnection(
        port=port, tls_cert=pem.cert, tls_key=pem.key, tls_ca=pki["ca"], retries=0, timeout_s=2
    )


async def _write(c: PlcConnection, values: dict[str, float]) -> int | None:
    """The exception code the PLC answers a write with (None: written)."""
    async with TagClient(c) as plc:
        try:
            await plc.write(values)
        except RequestRefused as exc:
            return exc.code
    return None


def write(c: PlcConnection, values: dict[str, float]) -> int | None:
    return asyncio.run(_write(c, values))


def read(c: PlcConnection, *tags: str) -> dict[str, float]:
    async def go() -> dict[str, float]:
        async with TagClient(c) as plc:
            return await plc.read(*tags)

    return asyncio.run(go())


@contextlib.contextmanager
def logged() -> Iterator[list[MutableMapping[str, Any]]]:
    """Every log event, whatever level an earlier test configured."""
    old = structlog.get_config()
    try:
        with structlog.testing.capture_logs() as logs:
            structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG))
            yield logs
    finally:
        structlog.configure(**old)


# what each role may write: (tag, value) -> least role
WRITES = [  # the level loop starts in manual here, so that its output holds still
    ("loop1.wsp", 62.0, Role.operator),
    ("loop1.out", 40.0, Role.operator),
    ("loop1.gain", 3.0, Role.engineer),
    ("loop1.out_hi", 95.0, Role.engineer),
    ("plant.outflow_valve_pct", 80.0, Role.engineer),
    ("lab.episode", 7.0, Role.engineer),
    ("loop1.auto", 1.0, Role.operator),
    ("lab.seed", 9.0, Role.engineer),  # an environment's reset(seed): not for viewers or operators
]


@pytest.mark.parametrize("who", ["viewer", "operator", "engineer", "no_role", "odd_role"])
def test_every_role_reads_and_writes_only_what_it_may(tls_plc: Any, pki: Any, who: str) -> None:
    role = Role.viewer if who in ("no_role", "odd_role") else Role[who]
    assert write(conn(tls_plc.port, pki, "engineer"), {"loop1.auto": 0}) is None
    c = conn(tls_plc.port, pki, who)
    assert read(c, "loop1.pv")["loop1.pv"] == pytest.approx(60.0, abs=1)  # every role reads
    for tag, value, least in WRITES:
        before = tls_plc.value(tag)
        with logged() as logs:
            code = write(c, {tag: value})
        if role >= least:
            assert code is None, (who, tag)
            assert tls_plc.value(tag) == pytest.approx(value), (who, tag)
        else:
            assert code == 1, (who, tag)  # illegal function, for this client
            assert tls_plc.value(tag) == before, (who, tag)  # nothing changed
            refused = [e for e in logs if e["event"] == "write_refused_by_role"]
            assert (
                refused and refused[0]["subject"] == f"CN={who.replace('_', '-')}-1,O=tanklab tests"
            )
            assert refused[0]["tags"] == [tag] and refused[0]["role"] == role.name


def test_a_role_that_is_not_a_utf8string_is_a_viewer(tls_plc: Any, pki: Any) -> None:
    c = conn(tls_plc.port, pki, "bad_der")
    assert read(c, "loop1.pv")
    assert write(c, {"loop1.wsp": 61.0}) == 1


def _no_modbus_answer(port: int, ctx: ssl.SSLContext | None) -> str:
    """What a client that should get nothing gets: 'closed', 'timeout' or 'handshake'."""
    frame = struct.pack(">HHHB", 1, 0, 6, 1) + struct.pack(">BHH", 3, 0x0040, 2)
    with socket.create_connection(("127.0.0.1", port), timeout=3) as raw:
        sock: socket.socket = raw
        if ctx is not None:
            try:
                sock = ctx.wrap_socket(raw, server_hostname="127.0.0.1")
            except (ssl.SSLError, OSError):
                return "handshake"
        try:
            sock.sendall(frame)
            got = sock.recv(100)
        except (ssl.SSLError, ConnectionError):
            return "closed"
        except TimeoutError:
            return "timeout"
        assert got == b"" or not got.startswith(frame[:2]), f"a Modbus answer: {got.hex()}"
        return "closed"


def test_plain_tcp_no_certificate_and_another_ca_get_no_modbus_answer(
    tls_plc: Any, pki: Any
) -> None:
    assert _no_modbus_answer(tls_plc.port, None) in ("closed", "timeout")
    bare = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    bare.load_verify_locations(cafile=pki["ca"])  # trusts the PLC, shows no certificate
    assert _no_modbus_answer(tls_plc.port, bare) in ("handshake", "closed")
    f: Pem = pki["foreign"]
    foreign = client_context(f.cert, f.key, pki["ca"])  # a certificate of another CA
    assert _no_modbus_answer(tls_plc.port, foreign) in ("handshake", "closed")
    with pytest.raises(PlcError):
        read(conn(tls_plc.port, pki, "foreign"), "loop1.pv")
    # a client that does not trust the PLC's CA refuses it in turn
    e: Pem = pki["engineer"]
    with pytest.raises(PlcError):
        read(PlcConnection(port=tls_plc.port, tls_cert=e.cert, tls_key=e.key,
                           tls_ca=f.cert, retries=0, timeout_s=2), "loop1.pv")  # fmt: skip
    # and the PLC went on serving the ones it should
    assert read(conn(tls_plc.port, pki, "viewer"), "loop1.pv")


def test_tls_1_2_is_the_least(tls_plc: Any, pki: Any) -> None:
    plc: Pem = pki["plc"]
    assert server_context(plc.cert, plc.key, pki["ca"]).minimum_version is ssl.TLSVersion.TLSv1_2
    e: Pem = pki["engineer"]
    for version in (ssl.TLSVersion.TLSv1_2, ssl.TLSVersion.TLSv1_3):
        ctx = client_context(e.cert, e.key, pki["ca"])
        ctx.minimum_version = ctx.maximum_version = version
        with (
            socket.create_connection(("127.0.0.1", tls_plc.port), 3) as raw,
            ctx.wrap_socket(raw, server_hostname="127.0.0.1") as s,
        ):
            assert s.version() == {"TLSv1_2": "TLSv1.2", "TLSv1_3": "TLSv1.3"}[version.name]
            s.sendall(struct.pack(">HHHB", 9, 0, 6, 1) + struct.pack(">BHH", 3, 0x0040, 2))
            assert s.recv(100)[:2] == b"\x00\x09"  # an answer to transaction 9


def test_the_hmi_cli_over_tls(tls_plc: Any, pki: Any) -> None:
    e: Pem = pki["engineer"]
    flags = ["--port", str(tls_plc.port), "--tls-cert", str(e.cert), "--tls-key", str(e.key),
             "--tls-ca", str(pki["ca"])]  # fmt: skip
    cli = [sys.executable, "-m", "hmi_client.cli"]
    r = subprocess.run([*cli, "write", "loop1.wsp=63.5", *flags], capture_output=True, text=True,
                       timeout=60, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert tls_plc.value("loop1.wsp") == 63.5
    r = subprocess.run([*cli, "read", "loop1.wsp", "--json", *flags], capture_output=True,
                       text=True, timeout=60, check=False)  # fmt: skip
    assert r.returncode == 0 and '"loop1.wsp": 63.5' in r.stdout, r.stderr
    v: Pem = pki["viewer"]
    viewer = ["--port", str(tls_plc.port), "--tls-cert", str(v.cert), "--tls-key", str(v.key),
              "--tls-ca", str(pki["ca"])]  # fmt: skip
    r = subprocess.run([*cli, "write", "loop1.wsp=64", *viewer], capture_output=True, text=True,
                       timeout=60, check=False)  # fmt: skip
    assert r.returncode == 1 and "exception 01 (illegal function)" in r.stderr
    assert tls_plc.value("loop1.wsp") == 63.5
    # plain Modbus/TCP from the same CLI gets nowhere
    r = subprocess.run([*cli, "read", "loop1.pv", "--port", str(tls_plc.port), "--timeout", "1"],
                       capture_output=True, text=True, timeout=60, check=False,
                       env={**os.environ, "TANKLAB_HMI_RETRIES": "0"})  # fmt: skip
    assert r.returncode == 1 and "PLC error" in r.stderr


def test_the_agent_takes_the_tls_flags(pki: Any, tmp_path: Path) -> None:
    from hmi_client import cli as hmi_cli
    from rl_agent import cli as agent_cli

    e: Pem = pki["engineer"]
    args = agent_cli.parser().parse_args(
        ["train", "--data", str(tmp_path), "--tls-cert", str(e.cert), "--tls-key", str(e.key),
         "--tls-ca", str(pki["ca"])]
    )  # fmt: skip
    c = hmi_cli.connection(args)
    assert c.tls == (e.cert, e.key, pki["ca"]) and c.port == TLS_PORT


def test_tls_configuration_errors_name_the_field(pki: Any, tmp_path: Path) -> None:
    plc: Pem = pki["plc"]
    cfg = EmulatorConfig(tls_cert=plc.cert, tls_key=plc.key, tls_ca=pki["ca"])
    assert cfg.port == TLS_PORT and cfg.tls is not None
    assert (
        EmulatorConfig(tls_cert=plc.cert, tls_key=plc.key, tls_ca=pki["ca"], port=8020).port == 8020
    )
    assert EmulatorConfig().port == 5020 and PlcConnection().port == 5020
    with pytest.raises(labconfig.ConfigInvalid, match="tls_key"):
        labconfig.load(EmulatorConfig, section="plc", overrides={"tls_cert": plc.cert,
                                                                 "tls_ca": pki["ca"]})  # fmt: skip
    with pytest.raises(labconfig.ConfigInvalid, match="is not a file"):
        labconfig.load(PlcConnection, section="hmi", overrides={
            "tls_cert": tmp_path / "nope.crt", "tls_key": plc.key, "tls_ca": pki["ca"]})  # fmt: skip
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate")
    r = subprocess.run(
        [sys.executable, "-m", "plc_emulator.cli", "serve", "--port", "0", "--tls-cert", str(junk),
         "--tls-key", str(plc.key), "--tls-ca", str(pki["ca"])],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert r.returncode == 2 and "plc.tls_cert" in r.stderr, r.stderr


def test_role_rules_and_der() -> None:
    assert der_utf8(encode_utf8("operator")) == "operator"
    assert der_utf8(b"\x0c\x81\x03abc") == "abc"  # long-form length
    for bad in (b"", b"\x0c", b"\x04\x03abc", b"\x0c\x05abc", b"\x0c\x83\x00\x00\x01a"):
        with pytest.raises(ValueError, match="role"):
            der_utf8(bad)
    assert Role.parse(" Engineer ") is Role.engineer and Role.parse("root") is None
    assert needs("loop2.wsp") is Role.operator and needs("loop2.gain") is Role.engineer
    assert needs("plant.pump_run") is Role.engineer
    assert refusal(Role.operator, ["loop1.wsp", "loop1.auto"]) is None
    assert refusal(Role.operator, ["loop1.wsp", "loop1.gain"]) is not None
    assert refusal(Role.viewer, []) is not None


def test_role_of_a_certificate(pki: Any) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    def der(p: Pem) -> bytes:
        return x509.load_pem_x509_certificate(p.cert.read_bytes()).public_bytes(
            serialization.Encoding.DER
        )

    assert role_of(der(pki["operator"]))[:2] == (Role.operator, "CN=operator-1,O=tanklab tests")
    assert role_of(der(pki["no_role"]))[0] is None
    assert role_of(der(pki["odd_role"]))[::2] == (None, "superuser")
