# A local polyc cluster: one router (with the REST plugin), one learner, one certifier
# and N rollout workers, on a private network, all connecting to the router.
#
#   deploy/build-images.sh                                # the polyc:latest image
#   docker-compose -f deploy/docker-compose.yml up -d --scale actor=2
#   curl http://127.0.0.1:8000/polyc/pendulum/certificates/**
#   curl http://127.0.0.1:8000/polyc/pendulum/status     # training … done (+ summary)
#   docker-compose -f deploy/docker-compose.yml down      # keeps the runs volume
#
# Settings come from environment variables (or a .env file next to this one):
#   POLYC_IMAGE, POLYC_TAG        image (polyc:latest)
#   POLYC_RUN, POLYC_ENV          run id (pendulum), environment (pendulum)
#   POLYC_SEED                    learner seed (0); actors derive theirs from their id
#   POLYC_BATCH_SIZE              transitions per update (auto: the env's default, 1024; quadrotor 4096)
#   POLYC_CHECKPOINT_EVERY        updates between checkpoints (auto: 5; quadrotor 25)
#   POLYC_MAX_ENV_STEPS           the learner's step budget (auto: 300000; quadrotor 2000000; 0 = none)
#   POLYC_POLISH_UPDATES          critic-only updates on the final policy before its certificate (80)
#   POLYC_N_ENVS, POLYC_N_STEPS   per actor: environments (2), steps per segment (1024)
#   POLYC_CERT_GRID               certifier grid (auto: 301x301 for pendulum, 43x43x43 for the car's slice)
#   POLYC_MC_TRIALS               certifier Monte-Carlo trials (1000)
#   POLYC_SOUND_TIME_LIMIT_S      seconds for each stage of a sound proof (600; a quarter for intermediate checkpoints)
#   POLYC_HOST_IP                 host address the router's ports bind to (127.0.0.1)
#   POLYC_ZENOH_PORT              host port of the router's Zenoh endpoint (7447)
#   POLYC_REST_PORT               host port of the router's REST plugin (8000)
#   RUST_LOG                      log filter (info,zenoh=warn)
version: "3.7"

x-polyc: &polyc
  image: ${POLYC_IMAGE:-polyc}:${POLYC_TAG:-latest}
  networks: [polyc]
  restart: unless-stopped
  environment:
    RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

services:
  router:
    <<: *polyc
    command: ["router", "--zenoh-config", "/etc/polyc/zenoh.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/polyc/zenoh.json5:ro
    ports:
      - "${POLYC_HOST_IP:-127.0.0.1}:${POLYC_ZENOH_PORT:-7447}:7447"
      - "${POLYC_HOST_IP:-127.0.0.1}:${POLYC_REST_PORT:-8000}:8000"

  learner:
    <<: *polyc
    # --resume continues the newest checkpoint on the volume (in the phase it was in),
    # or starts the run if there is none yet. The run ends by itself: solved (or the
    # step budget), critic polished, final checkpoint certified, summary.json on the
    # volume and `status: done`, which --linger keeps serving until the cluster stops.
    # To train for ever instead, add deploy/docker-compose.forever.yml.
    command:
      - learner
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --seed=${POLYC_SEED:-0}
      - --batch-size=${POLYC_BATCH_SIZE:-auto}
      - --checkpoint-every=${POLYC_CHECKPOINT_EVERY:-auto}
      - --max-env-steps=${POLYC_MAX_ENV_STEPS:-auto}
      - --critic-polish-updates=${POLYC_POLISH_UPDATES:-80}
      - --runs-dir=/runs
      - --resume
      - --linger
      - --zenoh-config=/etc/polyc/zenoh.json5
    volumes:
      - runs:/runs
      - ./zenoh/learner.json5:/etc/polyc/zenoh.json5:ro
    # Time to write the final checkpoint after SIGTERM.
    stop_grace_period: 30s
    depends_on: [router]

  certifier:
    <<: *polyc
    command:
      - certifier
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --grid=${POLYC_CERT_GRID:-auto}
      - --mc-trials=${POLYC_MC_TRIALS:-1000}
      - --sound-time-limit-s=${POLYC_SOUND_TIME_LIMIT_S:-600}
      - --runs-dir=/runs
      - --zenoh-config=/etc/polyc/zenoh.json5
    volumes:
      - runs:/runs
      - ./zenoh/certifier.json5:/etc/polyc/zenoh.json5:ro
    depends_on: [router]

  actor:
    <<: *polyc
    # No --worker, no --seed: each container's id is <hostname>-<pid> (hostnames
    # differ per container, so `--scale actor=N` gives N distinct workers) and its
    # seed is derived from that id.
    command:
      - actor
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --n-envs=${POLYC_N_ENVS:-2}
      - --n-steps=${POLYC_N_STEPS:-1024}
      - --zenoh-config=/etc/polyc/zenoh.json5
    volumes:
      - ./zenoh/actor.json5:/etc/polyc/zenoh.json5:ro
    depends_on: [router]

networks:
  polyc: {}

volumes:
  runs: {}
