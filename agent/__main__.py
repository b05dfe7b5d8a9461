"""`python -m agent` / `swarm agent`: parse the arguments, call :func:`agent.app.run`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.datagram import relay_address
from protocol.errors import SwarmError
from protocol.geodetic import add_swarm_origin_argument
from protocol.metrics import add_metrics_arguments, metrics_endpoint
from protocol.session import ZenohConfig, add_zenoh_arguments, zenoh_config_from_args


def _vec3(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z in metres, got {text!r}") from None
    return (x, y, z)


def _origin(text: str) -> tuple[float, float, float] | None:
    """``x,y,z``, or None for an empty value (a unit's unset ``${SWARM_ORIGIN}``)."""
    return _vec3(text) if text.strip() else None


def _add_mavsdk_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of a MAVSDK vehicle (``--vehicle mavsdk``): link, frame, takeoff, the
    ladder's landing, the geofence and PX4's failsafe parameters."""
    p.add_argument("--mavlink", default="udpin://0.0.0.0:14540",
                   help="MAVSDK connection URL (--vehicle mavsdk)")
    p.add_argument("--origin", type=_origin, default=None,
                   help="mavsdk: world ENU position x,y,z [m] of the vehicle's NED origin, "
                   "set by hand (default, or empty: from GPS, relative to --swarm-origin)")
    add_swarm_origin_argument(p, 'mavsdk: ')
    p.add_argument("--takeoff-alt", type=float, default=1.0, metavar="M",
                   help="mavsdk: climb M metres with PX4's takeoff before offboard "
                   "(0: no takeoff, enter offboard where the vehicle is; default 1.0)")
    p.add_argument("--end-action", choices=["land", "hold"], default="land",
                   help="mavsdk: what the vehicle does when the agent stops (default land)")
    p.add_argument("--link-timeout", type=float, default=0.6, metavar="S",
                   help="mavsdk: no telemetry for S seconds means the link is lost: the "
                   "vehicle's failsafe holds it, the agent publishes status lost")
    p.add_argument("--land-after", type=float, default=10.0, metavar="S",
                   help="nothing heard from the swarm (plans, missions, control) for S "
                   "seconds: land where it is (after hovering from 1 s; default 10)")
    p.add_argument("--fence-margin", type=float, default=1.0, metavar="M",
                   help="mavsdk: the geofence uploaded before arming is the scenario's "
                   "volume grown by M metres (default 1.0)")
    p.add_argument("--fence-action", choices=["hold", "land"], default="hold",
                   help="mavsdk: what PX4 does on a fence breach (GF_ACTION; default hold)")
    p.add_argument("--px4-failsafe", choices=["set", "check"], default="set",
                   help="mavsdk: PX4's failsafe parameters (COM_OF_LOSS_T, COM_OBL_RC_ACT, "
                   "NAV_DLL_ACT, COM_DL_LOSS_T, GF_ACTION): set those that would leave the "
                   "drone flying with nobody planning it, or only check them; either way "
                   "arming is refused, naming the parameter, if they stay unsafe")


def build_parser() -> argparse.ArgumentParser:
    p = commandline_parser(
        prog="swarm agent",
        description="Run one drone's agent: plan every 0.2 s against the neighbours' plans "
        "(buffered Voronoi cells, Clarabel QP), publish the plan over Zenoh, fly the vehicle. "
        "Without a goal (no --scenario/--goal and no mission from the coordinator) it holds "
        "its position. Stops cleanly on Ctrl-C/SIGTERM.",
    )
    p.add_argument("--id", required=True,
                   help="agent id ([A-Za-z0-9_-]{1,32}), or 'auto': claim the lowest free id "
                   "of --scenario (liveliness tokens; held while the agent runs)")
    p.add_argument("--claim-timeout", type=float, default=None,
                   help="--id auto: give up after this long [s] (default: wait for a free id)")
    p.add_argument("--swarm-id", default="default", help="swarm id (key prefix swarm/<id>/)")
    p.add_argument("--scenario", help="scenario to take the goal, bounds and planner from")
    p.add_argument("--goal", type=_vec3, help="goal x,y,z [m] (overrides the scenario's)")
    p.add_argument("--no-wait", action="store_true",
                   help="fly at once instead of waiting for the coordinator's start")
    p.add_argument("--vehicle", choices=["sim", "mavsdk"], default="sim")
    _add_mavsdk_arguments(p)
    p.add_argument("--setpoint-hz", type=float, default=50.0, help="setpoint rate (>= 50)")
    add_zenoh_arguments(p)
    p.add_argument("--lease", type=float, default=2.0,
                   help="zenoh link lease [s]: a frozen agent is noticed after this long")
    p.add_argument("--keep-alive", type=int, default=None, metavar="N",
                   help="zenoh keep-alives per lease (default zenoh's 4); on a lossy radio "
                   "use a longer lease and more of them, e.g. --lease 6 --keep-alive 12")
    p.add_argument("--vehicle-connect", metavar="ENDPOINT", default=None,
                   help="--vehicle sim: reach the sim's vehicle link at this endpoint (its "
                   "--vehicle-listen) with a second zenoh session, instead of through the "
                   "swarm's router; stands for a drone's onboard link, off the radio. It "
                   "logs in with the agent's credentials (--zenoh-config or "
                   "$SWARM_ZENOH_CONFIG), as on the router")
    p.add_argument("--plan-relay", metavar="HOST:PORT", default=None,
                   help="also send every plan as UDP datagrams to this plan relay (swarm "
                   "router --plan-relay) and take the neighbours' plans from it: a path "
                   "with no session to lose, for lossy radios")
    p.add_argument("--plan-copies", type=int, default=2, metavar="N",
                   help="datagrams per plan with --plan-relay (1..8, default 2): with a "
                   "delivery probability p each, a plan arrives with 1-(1-p)^N")
    p.add_argument("--plan-batches", choices=["off", "on", "near"], default="off",
                   help="on: take the neighbours' plans from the router's batches (swarm "
                   "router --plan-batches on) instead of one message per plan, for large "
                   "swarms (plans arrive up to one batch interval later); near: take only "
                   "this agent's personal batches (swarm router --plan-batches near): the "
                   "plans that can constrain it, and the ids of the senders far from it, "
                   "which it sets aside instead of ageing")
    add_metrics_arguments(p)
    p.add_argument("--publish-inputs", action="store_true",
                   help="publish what the planner is given each period (state, target, the "
                   "neighbours' predictions) on agent/<id>/inputs, so that a recording "
                   "replans exactly (swarm replay --replan); swarm up sets it while it records")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args)
    from agent.app import AgentConfig, run

    try:
        zc = zenoh_config_from_args(args, lease_s=args.lease, keep_alive=args.keep_alive)
        vz = None
        if args.vehicle_connect is not None:
            if args.vehicle != "sim":
                raise SwarmError("--vehicle-connect is for --vehicle sim only")
            # it logs in with the same credentials file as the router session
            vz = ZenohConfig.from_cli("client", connect=args.vehicle_connect, lease_s=2.0,
                                      config_file=args.zenoh_config)
        if args.takeoff_alt < 0:
            raise SwarmError(f"--takeoff-alt: {args.takeoff_alt} < 0")
        if not args.land_after > 1.0:
            raise SwarmError(f"--land-after: {args.land_after} s must be > 1 s (the hover)")
        if not args.fence_margin >= 0:
            raise SwarmError(f"--fence-margin: {args.fence_margin} < 0")
        if not args.link_timeout > 0:
            raise SwarmError(f"--link-timeout: {args.link_timeout} must be > 0")
        relay = relay_address(args.plan_relay)
        if not 1 <= args.plan_copies <= 8:
            raise SwarmError(f"--plan-copies: {args.plan_copies} is not in 1..8")
        metrics_port, metrics_host = metrics_endpoint(args)
        cfg = AgentConfig(agent_id=args.id, swarm=args.swarm_id, scenario=args.scenario,
                          goal=args.goal, vehicle=args.vehicle, mavlink=args.mavlink,
                          origin=args.origin, swarm_origin=args.swarm_origin, zenoh=zc,
                          wait_for_start=not args.no_wait,
                          setpoint_hz=args.setpoint_hz,
                          takeoff_alt_m=args.takeoff_alt or None,
                          end_action=args.end_action, link_timeout_s=args.link_timeout,
                          land_after_s=args.land_after, fence_margin_m=args.fence_margin,
                          fence_action=args.fence_action,
                          fix_failsafe=args.px4_failsafe == "set",
                          claim_timeout_s=args.claim_timeout, vehicle_zenoh=vz,
                          plan_relay=relay, plan_copies=args.plan_copies,
                          plan_batches=args.plan_batches != "off",
                          near_plans=args.plan_batches == "near",
                          publish_inputs=args.publish_inputs,
                          metrics_port=metrics_port, metrics_host=metrics_host)
        return run(cfg)
    except (SwarmError, ValueError) as exc:
        print(f"swarm agent: error: {exc}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
