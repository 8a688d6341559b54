# hadolint configuration for docker/*.Dockerfile (checked by tests/test_docker.py).
# Every finding fails the check (failure-threshold: info). A rule is ignored only with the reason
# on its line; tests/test_docker.py refuses an ignored rule without one.
failure-threshold: info
ignored:
  - DL3008  # apt versions: Debian replaces a package version in bookworm (security, point releases) and drops the old one from deb.debian.org, so exact pins break future builds; the pinned base tag fixes the release and the updates are wanted.
