"""The network path: measured (a probe's statistics, a profile file) and made (kernel delay).

``stats`` and ``profile``: a probe's round trip, jitter, loss and reordering, written as a
profile file that site, simulate and optimize read. ``delayer``: an NFQUEUE program that
holds each queued packet its one-way delay where the kernel has no netem; ``namespaces``:
``SiteNet``, sites in network namespaces over such delayers; ``stream``: a timed UDP
stream that measures the path. The delayer imports ``netfilterqueue`` (Linux, root) only
when it starts.
"""
