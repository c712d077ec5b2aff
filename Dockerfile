# The swarmloc images, from pinned dependencies (docker/constraints.txt):
#   runtime (the default): agents, simhub, collector, certificates. No rerun-sdk.
#   viewer: the same with the [viewer] extra (rerun-sdk), for the viewer service only.
# Both are python:3.11-slim with a virtual environment copied from the build
# stage, run as the unprivileged user swarm (uid 10001), and own /runs.

FROM python:3.11-slim AS build
ENV PIP_CONSTRAINT=/src/docker/constraints.txt PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY docker/constraints.txt ./docker/
COPY agent ./agent
COPY simhub ./simhub
COPY protocol ./protocol
COPY swarmloc ./swarmloc
RUN python -m venv /venv && /venv/bin/pip install . \
 && python -m venv /venv-viewer && /venv-viewer/bin/pip install ".[viewer]"

FROM python:3.11-slim AS base
RUN useradd --create-home --uid 10001 swarm && mkdir /runs && chown swarm:swarm /runs
# Rerun's usage analytics stay off in containers too.
ENV PATH=/venv/bin:$PATH CI=true PYTHONUNBUFFERED=1
USER swarm
WORKDIR /home/swarm
ENTRYPOINT ["swarmloc"]

FROM base AS viewer
COPY --from=build /venv-viewer /venv

FROM base AS runtime
COPY --from=build /venv /venv
