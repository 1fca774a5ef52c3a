# The service with the simulated rig (rig-sim on pseudo-terminals inside the container).
#   HILCTL_API_TOKEN=... docker compose -f docker/compose.yaml up --build
# Without HILCTL_API_TOKEN a token is generated at first start, printed once in the log and kept
# (mode 0600) in the data volume.
name: hilctl
services:
  hilctl:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: hilctl:latest
    init: true                   # an init as PID 1 reaps what a restarted loop leaves behind
    command: ["serve", "--sim", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8000:8000"   # loopback on the host: put a TLS proxy in front to expose it
    environment:
      HILCTL_API_TOKEN: ${HILCTL_API_TOKEN:-}
    volumes:
      - hilctl-data:/var/lib/hilctl/data
    # The loop runs as the image's user (uid 10001), not root: these limits are what let it
    # take SCHED_FIFO (priority up to rtprio; it asks for 80) and mlockall. A cap_add SYS_NICE
    # would not: capabilities added to a container reach root's processes, not a user's.
    ulimits:
      rtprio: 99
      memlock: -1                # unlimited: mlockall of the loop's whole address space
    shm_size: 64m                # the tick ring lives in /dev/shm
    stop_grace_period: 15s       # the loop makes the rig safe before it exits
    restart: unless-stopped
volumes:
  hilctl-data: {}
