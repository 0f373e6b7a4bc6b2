"""The network path: measured (a probe's statistics, a profile file) and made (kernel delay).

``delayer``: an NFQUEUE program that holds each queued packet its one-way delay where the
kernel has no netem; ``namespaces``: ``SiteNet``, sites in network namespaces over such
delayers; ``stream``: a timed UDP stream to measure the path. The delayer imports
``netfilterqueue`` (Linux, root) only when it starts.
"""
