# A DLP LightCrafter 4500 in pattern sequence mode firing a GigE Vision camera through its
# TRIG_OUT_1 line (hardware trigger), the board's HDMI input on X screen 1.
format: fringescan-rig
version: 1
name: LightCrafter 4500 + GigE camera, hardware trigger
camera:
  driver: aravis
  serial: "GV01"
  pixel_format: Mono12
  exposure_ms: 8
  trigger: hardware
  trigger_source: Line1
projector:
  driver: lightcrafter4500
  mode: pattern
  exposure_us: 8333
  period_us: 8333
  trigger_out: true
  screen: 1
  latency_ms: 0
turntable:
  driver: manual
calibration: rig-calibration.yml
capture:
  trigger: hardware
  retries: 2
