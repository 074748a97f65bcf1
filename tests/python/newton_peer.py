"""What every Python peer of a NEWTON run needs: the message classes from
the descriptors `newton schemas --out FILE` writes, and a zenoh client
configuration for a router endpoint."""
import json

import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


def classes(path, *names):
    """The protobuf classes of the fully qualified `names` (newton.RgbdFrame, ...)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(open(path, "rb").read())
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return [message_factory.GetMessageClass(pool.FindMessageTypeByName(n)) for n in names]


def client_config(endpoint):
    """A zenoh client of the router at `endpoint`, without scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf
