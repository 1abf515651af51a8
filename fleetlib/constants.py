"""Constants that more than one package needs, in one place.

The fleet file's checks, the simulator, the perception and the filter read these; nothing
else defines them again.
"""

from __future__ import annotations

# The robot: a Kobuki base (TurtleBot2), radius 0.177 m, diameter 0.354 m.
ROBOT_RADIUS_M = 0.177

# Where the simulator listens unless the fleet file's network.listen says otherwise, and where
# `fleet keys` / `echo` / `drive` connect without a fleet file (always loopback).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

# Connecting (fleetlib.bus): a session retries an endpoint that does not answer yet every
# CONNECT_RETRY_MS[0] ms at first, backing off to every CONNECT_RETRY_MS[1] ms. A client
# session (it needs its router to open) waits up to OPEN_WAIT_S for one by default; a command
# says on stderr what it still waits for after NOTICE_S, and `fleet keys` / `echo` / `drive`
# give up (exit 1) after their --wait (default INSPECT_WAIT_S).
CONNECT_RETRY_MS = (250, 1000)
OPEN_WAIT_S = 30.0
NOTICE_S = 3.0
INSPECT_WAIT_S = 5.0

# Merging (robot_agent.node): an agent whose sensors have been silent this long (wall
# seconds: a run's end, a paused replay) runs a merge round at every wait, with every newer
# posterior, instead of one per slam.merge_period_s of simulated time.
IDLE_WALL_S = 1.0

# A merge round (robot_agent.node) queries every peer it pulls at once, each query answered
# within QUERY_TIMEOUT_S + QUERY_TIMEOUT_PER_PEER_S x (the queries in flight) or counted as
# failed (the peer is retried after a back-off). The replies to N queries come from N peers
# through the same router links, and the round waits for the slowest: in a hundred-agent swarm
# on two cores, 69 % of the pulls after a partition healed missed a flat 2 s, 8-18 % missed
# this (docs/swarms.md, sixth session).
QUERY_TIMEOUT_S = 2.0
QUERY_TIMEOUT_PER_PEER_S = 0.06

# The agent's main loop (robot_agent.node) waits this long for a camera frame or a queued
# message before its periodic work (map at slam.map_rate_hz, stats, checkpoints); an input wakes
# it at once. 0.02 s cost an idle agent 1 % of a core (measured: 29 -> 13 CPU ticks in 30 s
# at 0.1 s), which a hundred agents on two cores cannot afford.
LOOP_WAIT_S = 0.1

# The words some fleet-file fields take (docs/interfaces.md, "Fleet file").
BEHAVIORS = ("waypoints", "spin", "wander", "teleop")
INITIAL_POSES = ("known", "unknown")
NETWORK_MODES = ("peer", "client")
# slam.motion_noise: "odometry" derives the motion noise from sensors.odometry (the
# simulator's wheel odometry model); "velocity" uses slam.motion_alphas (book Table 5.3).
MOTION_NOISE_MODELS = ("odometry", "velocity")
# slam.recovery: the SEIF's amortized mean recovery (docs/seif.md, "Mean recovery").
RECOVERY_STRATEGIES = ("block", "gauss_seidel", "cg", "exact")
# security.mode, and the identities a secure fleet has besides its robots (fleetlib.security).
SECURITY_MODES = ("none", "mtls")
SERVICE_IDENTITIES = ("sim", "operator", "observer", "router")

# An agent announces its landmark list (robot/<name>/landmarks) at once when the list changes,
# and otherwise (a new posterior revision, the heartbeat) every LANDMARKS_ANNOUNCE_S wall
# seconds. Every agent hears every peer's announcements, so their rate times the fleet size is
# what each agent receives: at 2 Hz, 198 messages a second per agent in a swarm of 100.
LANDMARKS_ANNOUNCE_S = 2.0
# ... and with many peers, every LANDMARKS_ANNOUNCE_PER_PEER_S per peer heard, whichever is
# longer: each agent then receives at most 1 / LANDMARKS_ANNOUNCE_PER_PEER_S heartbeats a
# second whatever the fleet's size (a swarm of 100: every 9.9 s, 10 a second per agent, where
# every 2 s made 50, the traffic and callbacks that grew with the square of the fleet).
# Fleets of up to 20 robots keep the 2 s.
LANDMARKS_ANNOUNCE_PER_PEER_S = 0.1
# Agent statistics (robot/<name>/stats) every STATS_PERIOD_S wall seconds, and with many peers
# every STATS_PERIOD_PER_PEER_S per peer (the message lists the revisions seen and held of
# every peer, so it grows with the fleet too): 5 s in a swarm of 100.
STATS_PERIOD_S = 1.0
STATS_PERIOD_PER_PEER_S = 0.05
# An agent whose next merge round is at least ADOPT_MIN_WAIT_S away (its CPU budget, a large
# fleet) checks every ADOPT_CHECK_S whether a peer announces a fresher consensus than its own
# merged map (Landmarks.fused), and takes it re-expressed in its own frame if that consensus
# fused every posterior version its own did or a later one (merger.fusion.adopt_merged).
ADOPT_MIN_WAIT_S = 10.0
ADOPT_CHECK_S = 5.0

# sim/status (SimStatus.contact_events) carries the first this many contact events of a run,
# each with the true pose and driven twist of the robots in it (fleet bench fleet reports them).
CONTACT_EVENTS_IN_STATUS = 20
# Merge turns (slam.merge_turns, merger.exchange.turn_of): in a group of at least this many
# robots mapping in their own frames, one member computes each round and the others adopt its
# consensus; two robots both compute every round (it costs little, and neither waits for the other).
MERGE_TURNS_MIN_GROUP = 3
# ... and in a group of at most this many, a follower asks the computing member for its own view
# of the consensus (robot/<name>/merged?for=<viewer>: exact, covariances included). In larger
# groups it takes the map as published and re-expresses it: a hundred agents on two cores (load
# average 250) answered views too late, adoptions fell from 1.84 to 0.18 per agent (docs/swarms.md).
MERGE_VIEWS_MAX_GROUP = 32
