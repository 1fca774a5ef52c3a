# hilctl: the operator service with the real-time loop under it.
# Build from the repository root:  docker build -f docker/Dockerfile -t hilctl .
# Simulated rig:                   docker compose -f docker/compose.yaml up
# Real rig: see docker/README.md (init, device pass-through, host network, rtprio, memlock).

FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY hilctl/ hilctl/
COPY drivers/ drivers/
COPY virtual_env/ virtual_env/
COPY protocols/ protocols/
COPY docker/install.sh docker/install.sh
RUN sh docker/install.sh /opt/hilctl

FROM python:3.11-slim
# a system user in dialout, so serial adapters (/dev/ttyACM*, /dev/ttyUSB*) open without root
RUN groupadd --system --gid 10001 hilctl \
    && useradd --system --uid 10001 --gid hilctl --groups dialout --create-home \
       --home-dir /var/lib/hilctl \
       hilctl \
    && install -d -o hilctl -g hilctl -m 0700 /var/lib/hilctl/data
COPY --from=build /opt/hilctl /opt/hilctl
COPY docker/healthcheck.py /opt/hilctl/healthcheck.py
ENV PATH=/opt/hilctl/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HILCTL_DATA_DIR=/var/lib/hilctl/data
USER 10001
WORKDIR /var/lib/hilctl
VOLUME ["/var/lib/hilctl/data"]
EXPOSE 8000
# on the address the running service was given (--host/--port, else HILCTL_HOST/HILCTL_PORT)
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-I", "/opt/hilctl/healthcheck.py"]
# PID 1 is an init (compose: init: true; docker run --init): see docker/README.md
ENTRYPOINT ["hilctl"]
# 0.0.0.0 inside the container only: compose publishes the port on the host's loopback
CMD ["serve", "--sim", "--host", "0.0.0.0"]
