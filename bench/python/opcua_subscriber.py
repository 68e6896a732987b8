"""One OPC UA client (asyncua) subscribed to a running tiltcam for a while:
FrameSeq, TiltX and TiltY with sampling interval 0, as a plant historian
would. bench/opcua-cost.sh runs it; prints how many notifications came.

    python opcua_subscriber.py URL SECONDS
"""

import asyncio
import sys

from asyncua import Client


class Count:
    def __init__(self):
        self.n = 0

    def datachange_notification(self, node, val, data):
        self.n += 1


async def main():
    url, seconds = sys.argv[1], float(sys.argv[2])
    async with Client(url=url, timeout=10) as client:
        uris = await client.get_namespace_array()
        ns = next(i for i, u in enumerate(uris) if u.startswith("urn:tiltcam:") and not u.endswith(":server"))
        device = await client.nodes.objects.get_child(f"{ns}:Tiltcam")
        nodes = [await device.get_child(f"{ns}:{n}") for n in ["FrameSeq", "TiltX", "TiltY"]]
        count = Count()
        sub = await client.create_subscription(50, count)
        await sub.subscribe_data_change(nodes, queuesize=100, sampling_interval=0)
        await asyncio.sleep(seconds)
        await sub.delete()
    print(f"{count.n} notifications in {seconds:g} s")


asyncio.run(main())
