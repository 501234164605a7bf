# The vsplan service.
#
#   docker build -t vsplan .
#   docker run -p 8000:8000 vsplan            # or: --network host -e VSPLAN_PORT=8123
#
# Build arguments (README, "Docker"):
#   BASE_IMAGE  the image every stage starts from: a Debian-like system with Python >= 3.11,
#               its venv module and useradd (default the official slim Python 3.11 image)
#   WHEELHOUSE  a folder of wheels inside the build context (`pip wheel ".[test]" setuptools
#               wheel -w DIR` on the host) to install from with --no-index; empty: the index
#
# Two stages: the first installs the service into a virtual environment; the second holds
# that environment alone -- no wheels, no test tools, no build context -- and compiles the
# planner's code into numba's disk cache as the service's user (~30 s, so that no container
# start pays it: numba reads a cache only where it could write, here ~/.cache/numba).

ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ARG WHEELHOUSE=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY . .
RUN set -eu; \
    python3 -m venv /opt/vsplan; \
    if [ -n "$WHEELHOUSE" ]; then \
        test -d "$WHEELHOUSE" || { echo "WHEELHOUSE=$WHEELHOUSE is not a folder of the build context" >&2; exit 1; }; \
        /opt/vsplan/bin/pip install --no-index --find-links "/src/$WHEELHOUSE" .; \
    else \
        /opt/vsplan/bin/pip install .; \
    fi

FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 PATH="/opt/vsplan/bin:${PATH}" VSPLAN_HOST=0.0.0.0 VSPLAN_PORT=8000
RUN useradd --create-home --uid 1000 vsplan
COPY --from=build /opt/vsplan /opt/vsplan
USER vsplan
WORKDIR /home/vsplan
# the planner's compiled code, compiled onto its disk cache (importing the planner does it)
RUN python -c "import vsplan.planner.pipeline"
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
  CMD python -c "import os, sys, urllib.request; port = os.environ.get('VSPLAN_PORT', '8000'); sys.exit(urllib.request.urlopen(f'http://127.0.0.1:{port}/health', timeout=4).status != 200)"
CMD ["vsplan", "serve"]
