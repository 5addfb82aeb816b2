# The virtual lab in containers: `docker compose up`. The same parts run on one machine
# without Docker as `tanklab lab`. Settings come from the environment (TANKLAB_SPEED, ...).

x-part: &part
  image: tanklab:latest
  build: .
  init: true

services:
  plc:
    <<: *part
    command: ["plc-emulator", "serve", "--host", "0.0.0.0", "--port", "502", "--log-json"]
    environment:
      TANKLAB_PLC_SPEED: "${TANKLAB_SPEED:-50}"
      TANKLAB_PLC_SEED: "${TANKLAB_SEED:-0}"
      TANKLAB_PLC_UNIT: "1"
    ports:
      - "${TANKLAB_PUBLISH_HOST:-127.0.0.1}:5020:502"   # loopback only unless widened
    sysctls:
      net.ipv4.ip_unprivileged_port_start: 0   # port 502 as the non-root user
    healthcheck:
      test: ["CMD", "hmi-client", "read", "loop1.pv", "--host", "127.0.0.1", "--port", "502", "--timeout", "2"]
      interval: 5s
      timeout: 10s
      retries: 6
      start_period: 5s
    restart: unless-stopped

  agent:
    <<: *part
    command: ["rl-agent", "train", "--data", "/data", "--episodes", "${TANKLAB_EPISODES:-12}", "--resume"]
    environment:
      TANKLAB_HMI_HOST: plc
      TANKLAB_HMI_PORT: "502"
      TANKLAB_AGENT_INIT_KP: "${TANKLAB_INIT_KP:-4.0}"
      TANKLAB_AGENT_SEED: "${TANKLAB_SEED:-0}"
    volumes:
      - data:/data
    depends_on:
      plc:
        condition: service_healthy
    restart: on-failure:3   # as `tanklab lab`: at most 3 restarts, each from the checkpoint

  hmi:
    <<: *part
    command: ["hmi-client", "run", "train", "--episodes", "${TANKLAB_EPISODES:-12}", "--hold-s", "${TANKLAB_HOLD_S:-240}",
              "--wait-for-gains", "--resume", "--out", "/data", "--json"]
    environment:
      TANKLAB_HMI_HOST: plc
      TANKLAB_HMI_PORT: "502"
    volumes:
      - data:/data
    depends_on:
      plc:
        condition: service_healthy
      agent:
        condition: service_started
    restart: on-failure:3   # --resume: the schedule goes on from events.jsonl

  dashboard:
    <<: *part
    # prints the URL to open, with its token (`docker compose logs dashboard`); bound off the
    # container's loopback, so reads need the token too
    command: ["hmi-client", "dashboard", "--http-host", "0.0.0.0", "--http-port", "8080",
              "--audit-log", "/data/dashboard-audit.jsonl"]
    environment:
      TANKLAB_HMI_HOST: plc
      TANKLAB_HMI_PORT: "502"
      TANKLAB_DASHBOARD_TOKEN: "${TANKLAB_DASHBOARD_TOKEN:-}"   # empty: a random one per start
    volumes:
      - data:/data
    ports:
      - "${TANKLAB_PUBLISH_HOST:-127.0.0.1}:8080:8080"
    depends_on:
      plc:
        condition: service_healthy
    restart: unless-stopped

volumes:
  data: {}
