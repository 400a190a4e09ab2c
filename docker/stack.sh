#!/usr/bin/env bash
# The Swarm stack of inkjet-dmpc (compose.yaml + docker/stack.yaml, docs/deploy.md).
#
# Usage: docker/stack.sh secrets [DIR]    the certificates in DIR as Swarm secrets
#        docker/stack.sh deploy [STACK]   check the swarm, then docker stack deploy
#
#   secrets  DIR (default $INKJET_CERTS_DIR, else .inkjet/certs) is what `inkjet cluster certs`
#            made: ca.pem and ROLE.pem, ROLE.key for router, coordinator, worker, plant-sim.
#            Each becomes the secret $INKJET_SECRETS-FILE (default inkjet-ca.pem, …); ca.key
#            is never read. A secret that exists with the same content is kept; one with
#            other content is refused (secrets cannot change: use a new INKJET_SECRETS).
#   deploy   STACK (default $INKJET_STACK, else inkjet) on this manager, once the swarm has a
#            node labelled inkjet.printer=true and every secret exists. INKJET_IPSEC=1 adds
#            docker/stack.ipsec.yaml (an encrypted overlay: needs ESP in every node's kernel).
#
# Other settings are compose.yaml's and docker/stack.yaml's (INKJET_IMAGE, INKJET_WORKERS,
# INKJET_ROUTER_PORT, …), read from the environment by `docker stack deploy`.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

PREFIX="${INKJET_SECRETS:-inkjet}"
FILES=(ca.pem)
for role in router coordinator worker plant-sim viewer; do FILES+=("$role.pem" "$role.key"); done
LABEL=org.inkjet.sha256

usage() { sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; }

need_manager() {
    need docker
    local state
    state=$(docker info --format '{{.Swarm.LocalNodeState}} {{.Swarm.ControlAvailable}}' 2>/dev/null) \
        || die "the Docker engine does not answer (is dockerd running?)"
    [ "$state" = "active true" ] || die "this engine is not a swarm manager (state: $state): \
run \`docker swarm init\` here, or this command on a manager (docs/deploy.md)"
}

create_secrets() {
    local dir="${1:-${INKJET_CERTS_DIR:-$REPO_ROOT/.inkjet/certs}}" file name sum old
    [ -d "$dir" ] || die "no directory $dir: make the certificates with \`inkjet cluster certs $dir\`"
    for file in "${FILES[@]}"; do
        [ -f "$dir/$file" ] || die "$dir/$file is missing: make it with \`inkjet cluster certs\` \
(--issue ROLE for one role)"
    done
    need_manager
    for file in "${FILES[@]}"; do
        name="$PREFIX-$file"
        sum=$(sha256_of "$dir/$file")
        if old=$(docker secret inspect -f "{{index .Spec.Labels \"$LABEL\"}}" "$name" 2>/dev/null); then
            [ "$old" = "$sum" ] || die "secret $name exists with other content than $dir/$file; \
secrets cannot change: create the new ones under another prefix (INKJET_SECRETS=$PREFIX-2) \
and deploy with it"
            reused "secret $name ($dir/$file, unchanged)"
            continue
        fi
        docker secret create --label "$LABEL=$sum" "$name" "$dir/$file" >/dev/null
        built "secret $name from $dir/$file"
    done
}

deploy() {
    local stack="${1:-${INKJET_STACK:-inkjet}}" labelled missing=() file files
    need_manager
    # shellcheck disable=SC2046
    labelled=$(docker node inspect -f '{{index .Spec.Labels "inkjet.printer"}}' \
        $(docker node ls -q) | grep -cx true || true)
    [ "$labelled" -ge 1 ] || die "no node is labelled inkjet.printer=true, where the router, \
the coordinator and the plant-sim run: \`docker node update --label-add inkjet.printer=true NODE\`"
    for file in "${FILES[@]}"; do
        docker secret inspect "$PREFIX-$file" >/dev/null 2>&1 || missing+=("$PREFIX-$file")
    done
    [ ${#missing[@]} -eq 0 ] || die "missing secrets: ${missing[*]}; create them with \
\`docker/stack.sh secrets CERTS_DIR\` (INKJET_SECRETS=$PREFIX)"
    image_exists "$APP_IMAGE" || log "warning: image $APP_IMAGE is not on this node; every node \
that runs a service needs it (make images, or docker save | docker load)"
    files=(-c "$REPO_ROOT/compose.yaml" -c "$DOCKER_DIR/stack.yaml")
    [ "${INKJET_IPSEC:-0}" = 1 ] && files+=(-c "$DOCKER_DIR/stack.ipsec.yaml")
    log "docker stack deploy ${files[*]} $stack (image $APP_IMAGE, secrets $PREFIX-*)"
    INKJET_IMAGE="$APP_IMAGE" INKJET_SECRETS="$PREFIX" \
        docker stack deploy --resolve-image never "${files[@]}" "$stack"
}

case "${1:-}" in
    secrets) shift; create_secrets "$@" ;;
    deploy) shift; deploy "$@" ;;
    -h|--help) usage ;;
    *) usage >&2; die "unknown command '${1:-}': secrets or deploy" ;;
esac
