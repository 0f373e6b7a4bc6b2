"""The packet mirror (thesis Ch 7.1.5, Fig 7.3): site → mirror → peer site, for links that
registered with an authenticated hello.

:mod:`.wire` is the hello/ACK/data/echo format, :mod:`.table` the pure forwarding
table with its counters, :mod:`.server` the UDP server around it (rate limits, far-host
delay, status), :mod:`.client` a site's or a probe's side (registration, wrapping).
"""

from .table import DROP_REASONS, ForwardingTable
from .wire import HELLO_SIZE, ACK_SIZE, Hello, decode_hello, encode_hello, link_id_for

__all__ = ["ForwardingTable", "DROP_REASONS", "Hello", "encode_hello", "decode_hello",
           "HELLO_SIZE", "ACK_SIZE", "link_id_for"]
