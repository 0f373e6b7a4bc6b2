# Manchester-Bristol, 230 km: 14.3 ms round trip, 0.34 ms jitter RMS.
# Thesis Table 2.1 (digest §8), on every link; the packet rate stays the session's.
#   docker compose -f docker-compose.yml -f docker/profiles/bristol.yml up
x-netem: &netem
  environment:
    COHAPTIC_LINK_1_2_RTT_S: "0.0143"
    COHAPTIC_LINK_1_3_RTT_S: "0.0143"
    COHAPTIC_LINK_2_3_RTT_S: "0.0143"
    COHAPTIC_NETEM_JITTER_S: "0.00034"

services:
  site1: *netem
  site2: *netem
  site3: *netem
