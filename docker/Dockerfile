# The one application image of inkjet-dmpc: every service (router, coordinator, plant_sim,
# region_worker) and the `inkjet` CLI, in a venv at /opt/inkjet, run as the non-root user
# `inkjet` under tini. Built by docker/build-app.sh from a context it assembles:
#   deps/    third-party wheels + requirements.txt with hashes (docker/build-wheelhouse.sh)
#   local/   wheels of the workspace packages
#   healthcheck.py
# Nothing is fetched during the build: pip runs with --no-index. Written for the classic
# builder too (no RUN --mount), so the wheels are installed in a first stage and only the
# venv is copied into the image.
ARG BASE_IMAGE=inkjet-dmpc-base:bookworm

# --- stage 1: the locked third-party dependencies in a venv ------------------------------
# Rebuilt only when deps/ (that is, uv.lock) changes.
FROM ${BASE_IMAGE} AS deps
COPY deps/ /wheels/deps/
RUN python3 -m venv /opt/inkjet \
    && /opt/inkjet/bin/pip install --no-index --find-links /wheels/deps --require-hashes \
        --no-cache-dir --disable-pip-version-check --no-input --progress-bar off \
        -r /wheels/deps/requirements.txt \
    && /opt/inkjet/bin/python -c "import numpy, scipy, piqp, zenoh, pydantic, matplotlib"

# --- stage 2: the application image --------------------------------------------------------
FROM ${BASE_IMAGE}
ARG INKJET_UID=10001
RUN groupadd --system --gid "${INKJET_UID}" inkjet \
    && useradd --system --uid "${INKJET_UID}" --gid inkjet --home-dir /var/lib/inkjet \
        --shell /usr/sbin/nologin inkjet \
    && install -d -o inkjet -g inkjet -m 0750 /var/lib/inkjet /var/lib/inkjet/state \
    && install -d -o inkjet -g inkjet -m 0770 /srv/printer
COPY --from=deps /opt/inkjet /opt/inkjet
# (mode 0755 comes from the context: the classic builder has no COPY --chmod)
COPY healthcheck.py /usr/local/bin/inkjet-healthcheck
ENV PATH=/opt/inkjet/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    VIRTUAL_ENV=/opt/inkjet \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    HOME=/var/lib/inkjet \
    INKJET_STATE_DIR=/var/lib/inkjet/state
WORKDIR /var/lib/inkjet
# tini is PID 1: it forwards SIGTERM to the service and reaps zombies.
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["inkjet", "--help"]

# The workspace wheels (inkjet-common's with its compiled kernels): small and changed by
# every source edit, so last, and only the steps from here on are rebuilt then.
COPY local/ /wheels/local/
RUN /opt/inkjet/bin/pip install --no-index --no-deps --no-cache-dir --disable-pip-version-check \
        --no-input --progress-bar off /wheels/local/*.whl \
    && rm -rf /wheels \
    && /opt/inkjet/bin/python -c "import inkjet._kernels"
USER inkjet:inkjet
# Last, so a new key costs one metadata step: build-app.sh compares it to skip builds.
ARG INKJET_KEY=unset
LABEL org.opencontainers.image.title=inkjet-dmpc org.inkjet.key=${INKJET_KEY}
