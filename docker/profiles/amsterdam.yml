# Manchester-Amsterdam, 496 km: 27.6 ms round trip, 4.54 ms jitter RMS.
# Thesis Table 2.1 (digest §8), on every link; the packet rate stays the session's.
#   docker compose -f docker-compose.yml -f docker/profiles/amsterdam.yml up
x-netem: &netem
  environment:
    COHAPTIC_LINK_1_2_RTT_S: "0.0276"
    COHAPTIC_LINK_1_3_RTT_S: "0.0276"
    COHAPTIC_LINK_2_3_RTT_S: "0.0276"
    COHAPTIC_NETEM_JITTER_S: "0.00454"

services:
  site1: *netem
  site2: *netem
  site3: *netem
