# One cohaptic site, for the compose demo (docker-compose.yml, docs/docker.md).
#
# The container starts as root because changing qdiscs needs CAP_NET_ADMIN in the effective
# set, which a non-root process does not get from `cap_add`; the entrypoint applies netem
# and then runs the site as the unprivileged user `cohaptic` (COHAPTIC_RUN_AS).
#
# BASE_IMAGE: any Debian bookworm image whose `python` and `pip` are a Python 3.11 that
# may install packages (python:3.11-slim-bookworm, or the stand-in that
# docker/compose-test.sh builds with debootstrap where the registry cannot be reached).
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# Every instruction is a layer, and on a copy-on-write-less storage driver (vfs, as in
# docker/compose-test.sh) each one copies the whole image: so the metadata and the user
# come first, while the image is small, and only the source follows the dependencies.
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 \
    COHAPTIC_RUN_AS=cohaptic
EXPOSE 8000 8080
ENTRYPOINT ["/opt/cohaptic/docker/netem-entrypoint.sh"]
CMD ["cohaptic", "--help"]
WORKDIR /opt/cohaptic
COPY pyproject.toml ./

# iproute2: tc and ip for the netem entrypoint (setpriv comes with the base's util-linux);
# iptables and libnetfilter-queue1: the kernel-path delayer where the kernel has no netem;
# skipped when the base already has them. Unpinned on purpose: the base's Debian release
# fixes the version. The user the sites run as (COHAPTIC_RUN_AS).
# hadolint ignore=DL3008
RUN if ! command -v tc >/dev/null || ! command -v ip >/dev/null || ! command -v iptables >/dev/null \
       || ! ldconfig -p | grep -q libnetfilter_queue.so.1; then \
      apt-get update \
      && apt-get install -y --no-install-recommends iproute2 iptables libnetfilter-queue1 \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
 && useradd --create-home --uid 10001 --user-group cohaptic \
 && python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt

# The project from the source tree (.dockerignore keeps out the venv, git and any secret).
# Installed as a wheel (static assets and presets are package data). The
# dependencies above come from pyproject.toml alone, so a source edit does not reinstall
# them. out/ is where a site writes (recordings), the one place the site's user may write.
# The kernel-path delayer's netfilterqueue comes as a wheel in docker/wheels/ when the
# context has one (docker/compose-test.sh builds it on the host: the image needs no gcc).
COPY . .
RUN if ls docker/wheels/*.whl >/dev/null 2>&1; then pip install --no-deps docker/wheels/*.whl; fi \
 && pip install --no-deps . \
 && chmod 755 docker/netem-entrypoint.sh \
 && mkdir -p out \
 && chown cohaptic:cohaptic out
