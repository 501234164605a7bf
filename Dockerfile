# vsplan service: docker build -t vsplan . && docker run -p 8000:8000 vsplan
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN useradd --create-home --uid 1000 vsplan
WORKDIR /home/vsplan/app
COPY --chown=vsplan:vsplan . .
# WORKDIR made the folder as root and COPY --chown does not change it: the venv goes here
RUN chown vsplan:vsplan /home/vsplan/app
USER vsplan
# the service and the planner, without the test tools (the README's first command adds them)
RUN python3 -m venv .venv && .venv/bin/pip install .
# the planner's compiled code into the image (numba's disk cache), so that no container
# start compiles it (~30 s)
RUN .venv/bin/python -c "from vsplan.planner.pipeline import warm_up; warm_up()"
ENV PATH="/home/vsplan/app/.venv/bin:${PATH}" VSPLAN_HOST=0.0.0.0 VSPLAN_PORT=8000

EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
  CMD python -c "import urllib.request, sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status != 200)"
CMD ["vsplan", "serve", "--host", "0.0.0.0"]
