# The built-in virtual rig as a rig file: what `fringescan scan` uses without --rig.
format: fringescan-rig
version: 1
name: virtual rig
camera:
  driver: virtual          # 1280x1024, 14-bit, shot and read noise
  exposure_ms: 10
projector:
  driver: virtual          # 1920x1080 DMD, 8-bit gray levels
turntable:
  driver: virtual
scene:
  object: bunny            # or sphere, cylinder, plane, step_gauge, dome, a mesh file (mm)
  seed: 0
  config:
    projector_bits: 8
