# The emulated rig: every device goes through its real library, with no hardware.
#  - camera: Basler through pypylon, served by pylon's own camera emulation
#    (PYLON_CAMEMU=1 in the environment gives the camera 0815-0000); each frame is what the
#    virtual scene below renders for the pattern on the projector, handed to pylon as an image
#    file and triggered and grabbed through the SDK (Mono16, 14 significant bits).
#  - projector: the screen projector, a full-screen window on X screen 1 (start a two-screen
#    Xvfb: `Xvfb :9 -screen 0 1280x1024x24 -screen 1 1920x1080x24 & export DISPLAY=:9`).
#  - turntable: a GRBL controller over pyserial, the built-in GRBL emulator on a pseudo-terminal.
# `bash scripts/emulated_rig.sh SESSION` sets all of that up and scans the bunny 12 x 30 deg.
format: fringescan-rig
version: 1
name: emulated rig (pylon emulation, screen on Xvfb, GRBL emulator)
camera:
  driver: basler
  serial: "0815-0000"
  pixel_format: Mono16
  exposure_ms: 10
projector:
  driver: screen
  screen: 1
  width: 1920
  height: 1080
  latency_ms: 0
turntable:
  driver: grbl-serial
  port: emulator
  units_per_degree: 1.0
  feed_deg_per_min: 36000
  settle_ms: 0
capture:
  trigger: software
  retries: 2
scene:
  object: bunny
  seed: 0
