# Three "hosts" that can only talk through the router: the learner and the certifier
# on network a, one actor on network b, another on network c, and the router on all
# three. Docker isolates bridge networks from each other, so a container on b has no
# route to a's addresses: every byte between the actors and the learner goes through
# the router, as it would between machines that only reach the router's host.
#
# The learner here is a Zenoh peer that also listens (tcp/0.0.0.0:7447 in its own
# container): it offers a direct endpoint, and the multi-host test checks that the
# actors on b and c cannot reach it while one-off containers on a can.
#
#   deploy/build-images.sh
#   docker-compose -f deploy/multihost/docker-compose.yml up -d
#
# Settings: the same environment variables as deploy/docker-compose.yml.
version: "3.7"

x-polyc: &polyc
  image: ${POLYC_IMAGE:-polyc}:${POLYC_TAG:-latest}
  restart: unless-stopped
  environment:
    RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

x-actor: &actor
  <<: *polyc
  volumes:
    - ../zenoh/actor.json5:/etc/polyc/zenoh.json5:ro
  depends_on: [router]

services:
  router:
    <<: *polyc
    command: ["router", "--zenoh-config", "/etc/polyc/zenoh.json5"]
    volumes:
      - ../zenoh/router.json5:/etc/polyc/zenoh.json5:ro
    networks: [a, b, c]
    ports:
      - "${POLYC_HOST_IP:-127.0.0.1}:${POLYC_ZENOH_PORT:-7447}:7447"
      - "${POLYC_HOST_IP:-127.0.0.1}:${POLYC_REST_PORT:-8000}:8000"

  learner:
    <<: *polyc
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
      - ./learner-peer.json5:/etc/polyc/zenoh.json5:ro
    networks: [a]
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
      - ../zenoh/certifier.json5:/etc/polyc/zenoh.json5:ro
    networks: [a]
    depends_on: [router]

  actor-b:
    <<: *actor
    command:
      - actor
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --worker=actor-b
      - --n-envs=${POLYC_N_ENVS:-2}
      - --n-steps=${POLYC_N_STEPS:-1024}
      - --zenoh-config=/etc/polyc/zenoh.json5
    networks: [b]

  actor-c:
    <<: *actor
    command:
      - actor
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --worker=actor-c
      - --n-envs=${POLYC_N_ENVS:-2}
      - --n-steps=${POLYC_N_STEPS:-1024}
      - --zenoh-config=/etc/polyc/zenoh.json5
    networks: [c]

networks:
  a: {}
  b: {}
  c: {}

volumes:
  runs: {}
