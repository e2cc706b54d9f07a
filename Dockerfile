# rooflander in a container (docs/operations.md, "Docker").
#   docker build -t rooflander .
#   docker run --rm --init rooflander                  # the bundled simulator demo
#   docker run --rm --init -v "$PWD/flightlogs:/home/rooflander/flightlogs" rooflander \
#       report flightlogs/<name>.mcap                  # the report of a logged flight
#   docker run --rm --init --network host --stop-timeout 30 rooflander \
#       fly --settings px4-sitl                        # PX4 SITL or a vehicle on the network
#   docker run --rm --init --network host --device /dev/ttyACM0 --stop-timeout 30 rooflander \
#       fly --connect serial:///dev/ttyACM0:921600     # a flight controller on USB
# The repo is installed in place (editable) so settings/ and scenarios/ ship with it.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# A dedicated user; dialout for a serial flight controller, video for cameras.
RUN useradd --system --create-home --home-dir /home/rooflander --shell /usr/sbin/nologin \
        --groups dialout,video rooflander

WORKDIR /opt/rooflander
# Dependencies first, in their own layer: rebuilt only when pyproject.toml changes.
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY app ./app
COPY sim ./sim
COPY settings ./settings
COPY scenarios ./scenarios
RUN pip install --no-deps -e . && rooflander settings > /dev/null

USER rooflander
WORKDIR /home/rooflander
ENV ROOFLANDER_LOG__DIR=/home/rooflander/flightlogs \
    MPLCONFIGDIR=/home/rooflander/.cache/matplotlib
RUN mkdir -p /home/rooflander/flightlogs
VOLUME ["/home/rooflander/flightlogs"]

# The installation is whole: the program starts and the settings load and validate.
HEALTHCHECK --interval=30s --timeout=10s --start-period=10s --retries=3 \
    CMD rooflander settings > /dev/null || exit 1

# SIGTERM (docker stop) makes the flight command Hold and flush its log: give it time
# with --stop-timeout 30.
STOPSIGNAL SIGTERM
ENTRYPOINT ["rooflander"]
CMD ["demo"]
