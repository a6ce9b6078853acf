# A typical lab rig: a 12-bit Basler camera, a video projector on the second display output,
# a GRBL-controlled rotary stage. Copy it, set the serial, screen and port that
# `fringescan devices` shows, calibrate (README: calibrating the rig) and set `calibration`.
format: fringescan-rig
version: 1
name: Basler + projector + GRBL turntable
camera:
  driver: basler
  serial: "40123456"       # `fringescan devices` lists the serial numbers
  pixel_format: Mono12
  exposure_ms: 33.4        # a whole number of 60 Hz projector frames (2 x 16.7 ms)
  gain_db: 0
  trigger: software
projector:
  driver: screen
  screen: 1                # the projector's display output
  width: 1920
  height: 1080
  latency_ms: 60           # display pipeline lag: measure it with `fringescan calibrate latency`
turntable:
  driver: grbl-serial
  port: /dev/ttyUSB0
  axis: X
  units_per_degree: 1.0    # GRBL's $100 set to steps per degree
  feed_deg_per_min: 720
  settle_ms: 500
calibration: rig-calibration.yml
capture:
  trigger: software
  settle_ms: 0
  retries: 2
  exposure_ms: camera
