# THE FIRST DEFAULT RULE SET, kept to compare against (scripts/compare/compare_event_rules.py): no
# exclusive groups, lane changes at any speed, `start` on any speeding up near rest. The rules in
# use are those of events.yaml; see docs/EVENTS.md for what changed and why.
#
# Driving events from CAN ground truth: each generated drive's CAN log decoded into the sparse
# kinematics table, the default rule set below run on a 10 Hz grid of the CAN clock, and the
# events found scored against the events the generator scripted (each drive's events.parquet).
# Writes `events` (a row per event), `event_matches` (found against scripted, and after the run
# event_matches/_report.md, _report.json and _summary.parquet: precision, recall and start / end
# errors per event type) and `event_spans` (where the data let the rules see anything).
#   dashflow synth out/synth --no-video --faults --drives 5 --minutes 3
#   dashflow run pipelines/events.yaml     # reads out/synth, writes out/events
# Other pipelines take the same rules with `rules_from: events.yaml` (pipelines/bench.yaml runs
# them on a model's predictions and on the labels of the same frames).
name: events_v1
drives:
  path: ${DASHFLOW_SYNTH:-../out/synth}
  can: ["can.csv", "can.log"]
output:
  path: ${DASHFLOW_OUT:-../out/events_v1}
stages:
  - id: read
    type: can_read
  - id: decode
    type: can_decode
    dbc: ${DASHFLOW_SYNTH:-../out/synth}/dashflow_synth.dbc
    kinematics:
      buses: [0]
      speed_kmh: { message: SPEED, signal: SPEED }
      yaw_rate_dps: { message: KINEMATICS, signal: YAW_RATE }
      lead_distance_m: { message: DSU_CRUISE, signal: LEAD_DISTANCE }
      lead_rel_speed_kmh: { message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }
      lead_present: { message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }
  # The default rule set. Signs as in the paper: a positive yaw rate turns right, a negative one
  # left. Accelerations in m/s^2, speeds in km/h, yaw rates in deg/s, headings in degrees.
  - id: events
    type: events
    input: decode.kinematics
    rate_hz: 10                  # rules run every 100 ms
    gap_periods: 5               # as the dataset builder: no signal across 5 of its periods
    # A logger silence of over 2 s cuts the grid; across a shorter one the rules keep their
    # state (where a signal is null nothing starts or ends an event, and the evaluation does not
    # score reference events that start or end there).
    segment_gap_s: 2.0
    derive:
      # km/h per second to m/s^2, from the instants either side (100 ms away).
      accel_mps2: derivative(speed_kmh) / 3.6
      # Heading change over the last 5 s, the integral of the yaw rate: a turn at a junction
      # turns the car by 45 to 90 degrees within 4 to 7 s.
      heading_5s_deg: integral(yaw_rate_dps, 5)
      # The yaw rate's magnitude held over 0.5 s, so a lane change's two lobes read as one pulse
      # across the instant where the yaw rate crosses zero.
      yaw_pulse_dps: rolling_max(abs(yaw_rate_dps), 0.5)
    rules:
      # At rest: below 1 km/h (wheel-speed sensors read 0 below about 1 km/h) for 0.5 s. The
      # event runs from the braking that led to it (decelerating by more than 0.3 m/s^2, about
      # the deceleration of coasting in gear) until the car has pulled away and stopped
      # accelerating by more than 0.3 m/s^2 above 5 km/h (walking pace).
      - event: stop
        enter: speed_kmh < 1
        enter_for_s: 0.5
        start_while: accel_mps2 < -0.3
        exit: speed_kmh > 5 AND accel_mps2 < 0.3
        peak: speed_kmh
        peak_by: min
      # Pulling away from rest: accelerating by more than 0.3 m/s^2 within 3 s of being below
      # 1 km/h, from the first speeding up until the acceleration falls below 0.3 m/s^2.
      - event: start
        enter: accel_mps2 > 0.3 AND rolling_min(speed_kmh, 3) < 1
        start_while: accel_mps2 > 0.05   # from the first speeding up (at rest it reads 0)
        exit: accel_mps2 <= 0.3
        peak: accel_mps2
      # Hard braking as telematics services score it: deceleration beyond 2.7 m/s^2 (about
      # 0.28 g) for at least 0.6 s above 25 km/h. The event is the speed dip: from the onset
      # of braking (0.3 m/s^2, as for a stop) until the car has sped up again and settled (the
      # acceleration back under 0.3 m/s^2 after a second and a half of more), or has held its
      # speed for a second. Braking that ends at rest is a stop, not a hard brake.
      - event: hard_brake
        enter: accel_mps2 < -2.7 AND speed_kmh > 25
        enter_for_s: 0.6
        start_while: accel_mps2 < -0.3
        exit: (accel_mps2 < 0.3 AND rolling_max(accel_mps2, 1.5) > 0.3) OR rolling_max(abs(accel_mps2), 1) < 0.3
        peak: -accel_mps2
        unless: [stop]
      # Turns: a heading change of more than 30 degrees within 5 s (a lane change turns the car
      # by under 10, a bend of a motorway by a few degrees in 5 s), from where the yaw rate
      # passes 1 deg/s until it falls back under it.
      - event: left_turn
        enter: heading_5s_deg < -30 AND yaw_rate_dps < -1
        start_while: yaw_rate_dps < -1
        exit: yaw_rate_dps >= -1
        peak: heading_5s_deg
        peak_by: min
      - event: right_turn
        enter: heading_5s_deg > 30 AND yaw_rate_dps > 1
        start_while: yaw_rate_dps > 1
        exit: yaw_rate_dps <= 1
        peak: heading_5s_deg
      # Lane changes: a yaw pulse with two opposite lobes of more than 1.5 deg/s each within
      # 1.5 s of each other (a lane change of 3 to 5 s at motorway speed peaks at 2 to 5 deg/s)
      # and little net heading change (under 10 degrees over the last 3 s, where a turn has
      # 30 or more). Left first turns left (negative), then back right. The event runs from
      # where the pulse passes 0.3 deg/s until the yaw rate settles under it.
      - event: lane_change_left
        enter: yaw_rate_dps > 1.5 AND rolling_min(yaw_rate_dps, 1.5) < -1.5 AND abs(integral(yaw_rate_dps, 3)) < 10
        start_while: yaw_pulse_dps > 0.3
        exit: abs(yaw_rate_dps) < 0.3
        peak: yaw_rate_dps
        peak_by: abs
      - event: lane_change_right
        enter: yaw_rate_dps < -1.5 AND rolling_max(yaw_rate_dps, 1.5) > 1.5 AND abs(integral(yaw_rate_dps, 3)) < 10
        start_while: yaw_pulse_dps > 0.3
        exit: abs(yaw_rate_dps) < 0.3
        peak: yaw_rate_dps
        peak_by: abs
      # The lead car (radar, about 2 Hz on the RAV4's DSU). It appears: present now, absent
      # 1 s ago (two radar messages), until it is closed in on or has been there for 5 s. Closing in: approaching it by
      # more than 5 km/h (1.4 m/s: within 10 s at 15 m). Overtake: right after closing in
      # (within 2 s), the close lead car (under 30 m) draws away slowly (0.5 to 9 km/h) as it
      # is passed, until the gap opens faster or it is lost. It disappears: the gap opens faster
      # than 9 km/h until the radar loses it (kept only where it is lost at the end). These
      # follow the generator's scripted lead sequence (appears, closed in on, overtaken, gone);
      # in the RAV4 log's traffic only closing in happens.
      - event: lead_appears
        enter: lead_present AND NOT lag(lead_present, 1) AND lead_rel_speed_kmh >= -5
        exit: NOT lead_present OR lead_rel_speed_kmh < -5 OR rolling_min(lead_present, 5) = 1
        peak: lead_distance_m
      - event: lead_closes_in
        enter: lead_present AND lead_rel_speed_kmh < -5
        min_duration_s: 1.0
        peak: lead_rel_speed_kmh
        peak_by: min
      - event: overtake
        enter: lead_present AND lead_distance_m < 30 AND lead_rel_speed_kmh BETWEEN 0.5 AND 9 AND rolling_min(lead_rel_speed_kmh, 2) < -5
        exit: NOT (lead_present AND lead_distance_m < 30 AND lead_rel_speed_kmh BETWEEN 0.5 AND 9)
        min_duration_s: 1.0
        peak: lead_distance_m
        peak_by: min
      - event: lead_disappears
        enter: lead_present AND lead_rel_speed_kmh > 9
        ends_with: NOT lead_present
        peak: lead_distance_m
  # The events the generator scripted for each drive, and the found ones scored against them.
  - id: script
    type: event_reference
    file: events.parquet
    source: script
  - id: eval
    type: event_eval
    inputs: { found: events, reference: script, observed: events.observed }
    tolerance_s: 0.5             # start and end within half a second count as on time
  - id: events_sink
    type: parquet_sink
    input: events
    table: events
  - id: matches_sink
    type: parquet_sink
    input: eval
    table: event_matches
  - id: spans_sink
    type: parquet_sink
    input: events.observed
    table: event_spans
