"""An OPC UA client nobody here wrote (asyncua, FreeOpcUa) against a running
`tiltcam demo --opcua`: tests/opcua.rs runs it and checks what it prints.

    python opcua_client.py URL USER PASSWORD SERVER_PKI_DIR WORK_DIR

It reads the server's certificate from its endpoints, browses to the Tiltcam object, reads TiltX with its EURange and
EngineeringUnits, subscribes for 2 s with sampling interval 0 (every
FrameSeq, TiltX and Heartbeat) and with a percent deadband, calls ForceKeyframe
anonymously (refused) and as the user on the Basic256Sha256 Sign&Encrypt
endpoint (done; then looks at the next frames' Keyframe), acknowledges
the alarms, and waits for the demo's injected camera stall to show as
StatusCode Bad and DeviceHealth FAILURE and as alarm events, and to clear, then re-references
(DeviceHealth CHECK_FUNCTION meanwhile). One JSON object on
stdout; the assertions are the Rust test's.
"""

import asyncio
import json
import shutil
import sys
import time
from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

SUBSCRIBE_S = 2.0
PUBLISH_MS = 50


def status_name(dv):
    """The DataValue's StatusCode by name (absent: Good)."""
    return dv.StatusCode.name if dv.StatusCode is not None else "Good"


class Recorder:
    """Every data change, by node name: (value, status name, source ts, server ts, client time)."""

    def __init__(self, names):
        self.names = names
        self.seen = {n: [] for n in names.values()}
        self.events = []

    def event_notification(self, event):
        self.events.append([event.Severity, event.Message.Text, event.SourceNode.to_string(), event.EventType.to_string()])

    def datachange_notification(self, node, val, data):
        dv = data.monitored_item.Value
        name = self.names[node.nodeid]
        status = status_name(dv)
        src = dv.SourceTimestamp.timestamp() if dv.SourceTimestamp else None
        srv = dv.ServerTimestamp.timestamp() if dv.ServerTimestamp else None
        self.seen[name].append((val, status, src, srv, time.time()))


async def device_of(client):
    """The namespace index of urn:tiltcam:<serial>, and the Tiltcam object's children by browse name."""
    uris = await client.get_namespace_array()
    ns = next(i for i, u in enumerate(uris) if u.startswith("urn:tiltcam:") and not u.endswith(":server"))
    device = await client.nodes.objects.get_child(f"{ns}:Tiltcam")
    children = {}
    for c in await device.get_children():
        bn = await c.read_browse_name()
        children[bn.Name] = (c, bn.NamespaceIndex)
    return uris[ns], ns, device, children


async def server_certificates(url, out):
    """The certificates the server presents in its endpoint descriptions (DER, hex)."""
    endpoints = await Client(url=url, timeout=10).connect_and_get_server_endpoints()
    out["endpoint_certificates"] = sorted({bytes(e.ServerCertificate).hex() for e in endpoints if e.ServerCertificate})


async def anonymous(url, out):
    async with Client(url=url, timeout=10) as client:
        uri, ns, device, children = await device_of(client)
        out["namespace"] = uri
        out["browse_names_ns"] = sorted({i for _, i in children.values()})
        out["namespace_index"] = ns
        out["children"] = sorted(children)
        tilt_x = children["TiltX"][0]
        dv = await tilt_x.read_data_value()
        eu_range = await (await tilt_x.get_child("0:EURange")).read_value()
        units = await (await tilt_x.get_child("0:EngineeringUnits")).read_value()
        out["tilt_x"] = {
            "value": dv.Value.Value,
            "status": status_name(dv),
            "type_definition": (await tilt_x.read_type_definition()).Identifier,
            "eu_range": [eu_range.Low, eu_range.High],
            "unit_id": units.UnitId,
            "unit_namespace": units.NamespaceUri,
            "unit_display": units.DisplayName.Text,
        }
        alarm_code = children["AlarmCode"][0]
        enum_values = await (await alarm_code.get_child("0:EnumValues")).read_value()
        out["alarm_names"] = {str(e.Value): e.DisplayName.Text for e in enum_values}
        identity = {}
        for name in ["Manufacturer", "Model", "SerialNumber", "SoftwareRevision"]:
            v = await children[name][0].read_value()
            identity[name] = v.Text if hasattr(v, "Text") else v
        out["identity"] = identity

        # Every frame: sampling interval 0, a queue deeper than a publishing interval's frames.
        # Heartbeat is the server's own count of its updates: each one it published shows there.
        every_names = ["FrameSeq", "TiltX", "Heartbeat"]
        every = Recorder({children[n][0].nodeid: n for n in every_names})
        sub = await client.create_subscription(PUBLISH_MS, every)
        await sub.subscribe_data_change([children[n][0] for n in every_names], queuesize=100, sampling_interval=0)
        # A 1 % deadband on TiltX's EURange (±10°: 0.2°), on a subscription of its own.
        banded = Recorder({tilt_x.nodeid: "TiltX"})
        sub2 = await client.create_subscription(PUBLISH_MS, banded)
        await sub2.deadband_monitor(tilt_x, 1.0, deadbandtype=2, queuesize=100)
        await asyncio.sleep(SUBSCRIBE_S)
        await sub.delete()
        await sub2.delete()
        out["every"] = {
            "seq": [[v, src] for v, _, src, *_ in every.seen["FrameSeq"]],
            "tilt_x": [[v, s, src] for v, s, src, *_ in every.seen["TiltX"]],
            "heartbeat": [[v, src] for v, _, src, *_ in every.seen["Heartbeat"]],
        }
        out["deadband"] = [[v, s] for v, s, *_ in banded.seen["TiltX"]]

        try:
            await device.call_method(children["ForceKeyframe"][0])
            out["anonymous_call"] = "done"
        except ua.UaStatusCodeError as e:
            out["anonymous_call"] = type(e).__name__


async def as_user(url, user, password, server_pki, work, out):
    client = Client(url=url, timeout=10)
    client.application_uri = "urn:tiltcam:test:asyncua-client"
    cert, key = await client.setup_self_signed_certificate(work / "client-key.pem", work / "client-cert.der")
    client.set_user(user)
    client.set_password(password)
    await client.set_security(SecurityPolicyBasic256Sha256, str(cert), str(key), mode=ua.MessageSecurityMode.SignAndEncrypt)
    # The server refuses a client certificate it does not trust, and puts it
    # into rejected/: the administrator's step is to move it to trusted/.
    try:
        await client.connect()
        out["first_secure_connect"] = "accepted"
    except Exception as e:  # noqa: BLE001 - whatever asyncua raises for the refusal
        out["first_secure_connect"] = type(e).__name__
        rejected = list((server_pki / "rejected").glob("*.der"))
        out["rejected_certificates"] = len(rejected)
        (server_pki / "trusted").mkdir(parents=True, exist_ok=True)
        for r in rejected:
            shutil.move(str(r), str(server_pki / "trusted" / r.name))
        client = Client(url=url, timeout=10)
        client.application_uri = "urn:tiltcam:test:asyncua-client"
        client.set_user(user)
        client.set_password(password)
        await client.set_security(SecurityPolicyBasic256Sha256, str(cert), str(key), mode=ua.MessageSecurityMode.SignAndEncrypt)
        await client.connect()
    try:
        out["secure_policy"] = client.security_policy.URI
        _, _, device, children = await device_of(client)
        names = {children[n][0].nodeid: n for n in ["FrameSeq", "Keyframe"]}
        frames = Recorder(names)
        sub = await client.create_subscription(PUBLISH_MS, frames)
        await sub.subscribe_data_change([children[n][0] for n in ["FrameSeq", "Keyframe"]], queuesize=100, sampling_interval=0)
        await asyncio.sleep(0.5)
        answer = await device.call_method(children["ForceKeyframe"][0])
        out["user_call"] = answer
        at = await children["FrameSeq"][0].read_value()
        out["seq_at_answer"] = at
        await asyncio.sleep(0.5)
        # Pair each FrameSeq with the Keyframe of the same frame (the same source timestamp).
        kind = {src: v for v, _, src, *_ in frames.seen["Keyframe"]}
        seqs = {src: v for v, _, src, *_ in frames.seen["FrameSeq"]}
        last = None
        keyframe_of = {}
        for src in sorted(set(kind) | set(seqs)):
            if src in kind:
                last = kind[src]
            if src in seqs and last is not None:
                keyframe_of[seqs[src]] = last
        # Frames captured before the answer may still be in flight: one of the next three.
        out["keyframe_after"] = {str(s): keyframe_of.get(s) for s in [at + 1, at + 2, at + 3]}
        out["ack_alarms"] = await device.call_method(children["AckAlarms"][0])
        await sub.delete()

        # The demo's camera stall: TiltX Bad and DeviceHealth FAILURE, then back.
        names = {children[n][0].nodeid: n for n in ["TiltX", "DeviceHealth"]}
        fault = Recorder(names)
        sub = await client.create_subscription(PUBLISH_MS, fault)
        # The StatusValue trigger (a DataChangeFilter without deadband): async-opcua
        # reports a change of the status alone only with it.
        await sub.deadband_monitor([children[n][0] for n in ["TiltX", "DeviceHealth"]], 0, deadbandtype=0, queuesize=100)
        # The alarms as events on the device object: the stall raised and cleared.
        await sub.subscribe_events(device, ua.ObjectIds.BaseEventType, queuesize=100)
        deadline = time.time() + 60
        while time.time() < deadline:
            statuses = [s for _, s, *_ in fault.seen["TiltX"]]
            bad_at = next((i for i, s in enumerate(statuses) if s.startswith("Bad")), None)
            if bad_at is not None and any(s == "Good" for s in statuses[bad_at:]):
                break
            await asyncio.sleep(0.2)
        await sub.delete()
        tilt = fault.seen["TiltX"]
        out["fault_statuses"] = sorted({s for _, s, *_ in tilt})
        out["fault_health"] = sorted({v for v, *_ in fault.seen["DeviceHealth"]})
        out["events"] = fault.events
        out["device_node"] = device.nodeid.to_string()
        # The stall as the client saw it: the last good frame's capture to the first Bad's server time.
        first_bad = next((i for i, (_, s, *_) in enumerate(tilt) if s.startswith("Bad")), None)
        if first_bad is not None and first_bad > 0:
            out["fault_shown_after_ms"] = round((tilt[first_bad][3] - tilt[first_bad - 1][2]) * 1000, 1)

        # ReReference: DeviceHealth CHECK_FUNCTION (2) while it is in progress, then back.
        health = Recorder({children["DeviceHealth"][0].nodeid: "DeviceHealth"})
        sub = await client.create_subscription(PUBLISH_MS, health)
        await sub.subscribe_data_change([children["DeviceHealth"][0]], queuesize=100, sampling_interval=0)
        # The call only once the subscription delivers (its first value), so
        # that a short re-reference cannot begin and end before it is live.
        seen = health.seen["DeviceHealth"]
        deadline = time.time() + 10
        while not seen and time.time() < deadline:
            await asyncio.sleep(0.05)
        out["rereference_call"] = await device.call_method(children["ReReference"][0])
        # Until the health is back where it started (or 5 s).
        deadline = time.time() + 5
        while time.time() < deadline and not (len(seen) > 1 and seen[-1][0] == seen[0][0]):
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)
        await sub.delete()
        out["rereference_health"] = [v for v, *_ in health.seen["DeviceHealth"]]
    finally:
        await client.disconnect()


async def main():
    url, user, password, server_pki, work = sys.argv[1:6]
    out = {}
    await server_certificates(url, out)
    await anonymous(url, out)
    await as_user(url, user, password, Path(server_pki), Path(work), out)
    print(json.dumps(out))


asyncio.run(main())
