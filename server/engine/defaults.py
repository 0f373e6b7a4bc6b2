"""Defaults in one place: the thesis's constants (Tables 4.1, 6.1, 8.1).

Every number here is SI. Sessions override them; nothing else should hard-code them.
"""

from __future__ import annotations

CONTROL_PERIOD_S = 1e-3          # Tc, 1 kHz haptic rate
PACKET_PERIOD_S = 8e-3           # Tt = N*Tc with N = 8 (125 Hz, Ch 7.1.5)
HAND_MASS_KG = 0.1               # mh, hand + device
BOX_MASS_KG = 0.4                # mo, each local copy
BOX_HALF_EXTENTS_M = (0.02, 0.02, 0.02)
BOX_DAMPING_N_S_PER_M = 1.0      # bw in free motion (Ch 6 A.1): stops the box once released
WALL_SURFACE_Y_M = -0.06         # Figs 7.5, 8.7
WALL_STIFFNESS_N_PER_M = 1000.0  # kw in contact
WALL_DAMPING_N_S_PER_M = 10.0    # bw in contact
FEEDBACK_GAIN = 1.0              # kfb, eq 5.8
FEEDFORWARD_GAIN = 0.5           # kff, eq 5.8
CONTACT_IMPULSE_SAMPLES = 2      # Nc, eq 7.2
MAX_FORCE_N = 15.0               # a desktop device's peak force (pantograph / PHANTOM class)

# Receiver behaviour (thesis 9.2: lost-packet recovery by extrapolation).
MAX_EXTRAPOLATION_S = 0.05       # never extrapolate a peer further than this past its packet
LINK_SILENT_AFTER_S = 0.25       # no packet for this long: the link is silent
LINK_FADE_S = 0.5                # couplers fade out/in over this time (no jolt)
SYNC_GUARD_M = 0.10              # a copy this far from ours (5 box widths): synchronisation
                                 # has failed (e.g. delays far beyond the design); fade out
SYNC_GUARD_HOLD_S = 1.0          # ... stay out this long, then fade back in
SYNC_GUARD_FADE_S = 0.05         # a tripped link fades out this fast (a diverging coupling
                                 # can e-fold in tens of ms; 0.5 s would be too late)
RUNAWAY_SPEED_M_PER_S = 2.0      # a box faster than any desktop device's hand: the couplers
RUNAWAY_RADIUS_M = 0.5           # (or beyond this from its start) are driving it; trip all links

# Plausible ranges (safety): what a packet or a device sample may carry before it is
# refused, and how a copy that left them comes back (engine/limits.py, engine/recovery.py).
WORKSPACE_HALF_EXTENT_M = 0.5    # the VE's workspace: the box's start +- this on each axis
PLAUSIBLE_SPEED_M_PER_S = 5.0    # no hand or box moves faster (a fast human reach is ~2 m/s)
PLAUSIBLE_FORCE_N = 200.0        # no interaction force is larger (a penalty coupler of
                                 # 2000 N/m pressed a whole box width deep: 80 N)
RECOVERY_SPEED_M_PER_S = 0.5     # a re-synchronising copy moves at most this fast ...
RECOVERY_MIN_S = 0.5             # ... over at least this long (minimum-jerk path)
SPLIT_AFTER_S = 1.0              # every live peer beyond the engage limit this long: split

# Simulated human arm (hand impedance toward the user's intended position).
# Relaxed-grasp values of the order reported for the human arm/hand in haptics
# (e.g. Hogan 1989; Kuchenbecker et al. 2003: damping a few N*s/m, stiffness 1e2 N/m).
ARM_STIFFNESS_N_PER_M = 100.0
ARM_DAMPING_N_S_PER_M = 4.0

# A robust design's default delay margin: stable over [RTT − M, RTT + M] (docs/analysis.md).
# Here, not in the analysis, so the CLI can show it without importing scipy.
DELAY_MARGIN_MS = 48.0
