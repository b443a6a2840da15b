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
name: events
drives:
  path: ${DASHFLOW_SYNTH:-../out/synth}
  can: ["can.csv", "can.log"]
output:
  path: ${DASHFLOW_OUT:-../out/events}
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
  # left. Units: accelerations in m/s^2, speeds in km/h, yaw rates in deg/s, headings in degrees,
  # times in s. `keep_if` and `score` are over the whole event (event_min / event_max /
  # event_mean / event_integral of a signal over its instants).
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
      # At rest: under 1 km/h (wheel-speed sensors read 0 below about 1 km/h) for the last 1 s,
      # so that a rolling stop or a creep that touches 0 is no rest.
      at_rest: rolling_max(speed_kmh, 1) < 1
      # Heading change over the last 5 s, the integral of the yaw rate: a turn at a junction
      # turns the car by 45 to 90 degrees within 4 to 9 s.
      heading_5s_deg: integral(yaw_rate_dps, 5)
      # Heading change over the last 3 s: how far a lane change turns the car out of its lane
      # (3 to 9 degrees at 40 km/h and above, where an S-bend turns it by 15 or more).
      heading_3s_deg: integral(yaw_rate_dps, 3)
      # The yaw rate's magnitude held over 0.5 s, so a lane change's two lobes read as one pulse
      # across the instant where the yaw rate crosses zero.
      yaw_pulse_dps: rolling_max(abs(yaw_rate_dps), 0.5)
    # Manoeuvres that exclude each other: the car cannot turn left and right at once, nor change
    # lanes to both sides, nor change lanes while it turns at a junction. Where events of one
    # group overlap, the one with the highest `score` (the degrees of heading change it accounts
    # for, in every rule of the group) stays; the events table counts the others on it
    # (`suppressed`, `suppressed_events`, `runner_up_score`).
    exclusive:
      heading: [left_turn, right_turn, lane_change_left, lane_change_right]
    rules:
      # At rest (under 1 km/h) for 1 s. The event runs from the braking that led to it
      # (decelerating by more than 0.3 m/s^2, about the deceleration of coasting in gear) until
      # the car has pulled away above 5 km/h (walking pace) and stopped accelerating by more than
      # 0.3 m/s^2. Between 1 and 5 km/h the stop holds (hysteresis): creeping in a queue is part
      # of the stop.
      - event: stop
        enter: speed_kmh < 1
        enter_for_s: 1.0
        start_while: accel_mps2 < -0.3
        exit: speed_kmh > 5 AND accel_mps2 < 0.3
        peak: speed_kmh
        peak_by: min
      # Pulling away from rest: accelerating by more than 0.3 m/s^2 above 5 km/h within 10 s of
      # having been at rest for 1 s, from the first speeding up (0.05 m/s^2; at rest it reads 0),
      # which must be under 5 km/h (the logger may miss the instant the car leaves rest), until
      # the acceleration falls to 0.3 m/s^2. Creeping between 0 and 5 km/h is no start.
      - event: start
        enter: speed_kmh > 5 AND rolling_max(at_rest, 10) = 1 AND accel_mps2 > 0.3
        start_while: accel_mps2 > 0.05
        exit: accel_mps2 <= 0.3
        keep_if: event_min(speed_kmh) < 5   # from walking pace, not speeding up after a stop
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
      # Turns: a sharp heading change (more than 30 degrees within 5 s; a bend of a motorway
      # turns the car by a few degrees in 5 s), from where the yaw rate passes 1 deg/s until it
      # falls back under it, that is sustained: the heading over the whole event changes by 30
      # degrees or more (an S-bend's lobes each turn the car by less, and back).
      - event: left_turn
        enter: heading_5s_deg < -30 AND yaw_rate_dps < -1
        start_while: yaw_rate_dps < -1
        exit: yaw_rate_dps >= -1
        keep_if: event_integral(yaw_rate_dps) <= -30
        score: abs(event_integral(yaw_rate_dps))
        peak: heading_5s_deg
        peak_by: min
      - event: right_turn
        enter: heading_5s_deg > 30 AND yaw_rate_dps > 1
        start_while: yaw_rate_dps > 1
        exit: yaw_rate_dps <= 1
        keep_if: event_integral(yaw_rate_dps) >= 30
        score: abs(event_integral(yaw_rate_dps))
        peak: heading_5s_deg
      # Lane changes: a yaw pulse with two opposite lobes of more than 1.5 deg/s each within
      # 1.5 s of each other (a lane change of 3 to 5 s at motorway speed peaks at 2 to 5 deg/s).
      # Left first turns left (negative), then back right. The event runs from where the pulse
      # passes 0.3 deg/s until the yaw rate settles under it. Kept only where it is a lane change
      # as a driver makes one: at 30 km/h or more throughout (at walking pace the same yaw is a
      # bend), out of the lane by under 14 degrees (3 s of heading change), and back to the old
      # heading within 3 degrees over the event. Its score is the heading change out (half of
      # all it turns).
      - event: lane_change_left
        enter: yaw_rate_dps > 1.5 AND rolling_min(yaw_rate_dps, 1.5) < -1.5
        start_while: yaw_pulse_dps > 0.3
        exit: abs(yaw_rate_dps) < 0.3
        keep_if: event_min(speed_kmh) >= 30 AND event_max(abs(heading_3s_deg)) < 14 AND abs(event_integral(yaw_rate_dps)) < 3
        score: event_integral(abs(yaw_rate_dps)) / 2
        peak: yaw_rate_dps
        peak_by: abs
      - event: lane_change_right
        enter: yaw_rate_dps < -1.5 AND rolling_max(yaw_rate_dps, 1.5) > 1.5
        start_while: yaw_pulse_dps > 0.3
        exit: abs(yaw_rate_dps) < 0.3
        keep_if: event_min(speed_kmh) >= 30 AND event_max(abs(heading_3s_deg)) < 14 AND abs(event_integral(yaw_rate_dps)) < 3
        score: event_integral(abs(yaw_rate_dps)) / 2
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
