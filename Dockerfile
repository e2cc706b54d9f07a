# rooflander in a container.
#   docker build -t rooflander .
#   docker run --rm rooflander                      # the bundled simulator demo
#   docker run --rm --network host rooflander fly --settings px4-sitl   # a real vehicle
# The repo is installed in place (editable) so settings/ and scenarios/ ship with it.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN useradd --system --create-home --home-dir /home/rooflander --shell /usr/sbin/nologin rooflander

WORKDIR /opt/rooflander
COPY pyproject.toml README.md ./
COPY app ./app
COPY sim ./sim
COPY settings ./settings
COPY scenarios ./scenarios
RUN pip install -e . && rooflander settings > /dev/null

USER rooflander
WORKDIR /home/rooflander
ENV ROOFLANDER_LOG__DIR=/home/rooflander/flightlogs

# The settings load and validate: the installation is whole.
HEALTHCHECK --interval=30s --timeout=10s --start-period=10s --retries=3 \
    CMD rooflander settings > /dev/null || exit 1

ENTRYPOINT ["rooflander"]
CMD ["demo"]
