# hadolint settings for deploy/Dockerfile*.
ignored:
  # Pinning exact Debian/Ubuntu package versions breaks the build whenever the archive moves on
  # (security updates replace the pinned version); the base image tags are what we pin.
  - DL3008
