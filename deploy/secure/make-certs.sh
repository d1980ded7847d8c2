#!/usr/bin/env bash
# Generates everything the secure profile needs that must not be committed: a CA, one
# certificate and key per role, a random password per role, the router's user/password
# dictionary, and each role's Zenoh config rendered from the templates next to this
# script (deploy/secure/<role>.json5) with the paths and password filled in.
#
#   deploy/secure/make-certs.sh OUT_DIR
#
# OUT_DIR (created; must not hold an earlier CA, so a re-run never mixes two CAs):
#   ca/ca.pem, ca/ca.key          the CA (keep ca.key offline: it mints identities)
#   <role>/ca.pem                 the CA certificate, to verify the other side
#   <role>/cert.pem, key.pem      the role's certificate (CN = role name) and key
#   <role>/password               the role's Zenoh password (its user name is the role's;
#                                 not for the router, which checks them)
#   <role>/zenoh.json5            the role's Zenoh config (absolute paths into OUT_DIR)
#   router/usrpwd.txt             the router's `user:password` dictionary
# for role in router learner certifier actor dashboard. Each <role>/ directory is all
# that role needs, so a machine (or container) running one role gets only its own key
# and password. Paths inside zenoh.json5 are absolute: mount or copy a <role>/
# directory at the same path, or edit the four paths.
#
# Needs openssl (1.1.1 or 3.x).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
[ $# -eq 1 ] || { echo "usage: $0 OUT_DIR" >&2; exit 2; }
command -v openssl >/dev/null || { echo "make-certs: openssl is not installed" >&2; exit 1; }
mkdir -p "$1"
out="$(cd "$1" && pwd)"
if [ -e "$out/ca/ca.key" ]; then
  echo "make-certs: $out already holds a CA ($out/ca/ca.key); use a new directory" >&2
  exit 1
fi
case "$out" in *[\"\\]*) echo "make-certs: OUT_DIR must not contain quotes or backslashes: $out" >&2; exit 1 ;; esac

roles=(router learner certifier actor dashboard)
# The names a role's certificate is valid for: the compose service name, and loopback
# for tests and single-machine use. Clients check only the router's (its name is what
# they connect to); the others carry them for symmetry and router-to-router links.
days="${POLYC_CERT_DAYS:-825}"
umask 077
tmp="$(mktemp -d "${TMPDIR:-/tmp}/polyc-certs.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT

mkdir -p "$out/ca"
openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca/ca.key" 2>/dev/null
openssl req -x509 -new -key "$out/ca/ca.key" -sha256 -days "$days" \
  -subj "/O=polyc/CN=polyc secure profile CA" \
  -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
  -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out "$out/ca/ca.pem"

: >"$tmp/usrpwd.txt"
for role in "${roles[@]}"; do
  d="$out/$role"
  mkdir -p "$d"
  cp "$out/ca/ca.pem" "$d/ca.pem"
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$d/key.pem" 2>/dev/null
  openssl req -new -key "$d/key.pem" -subj "/O=polyc/CN=$role" -out "$tmp/$role.csr"
  if [ "$role" = router ]; then
    usage="serverAuth,clientAuth"
  else
    usage="clientAuth"
  fi
  cat >"$tmp/$role.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=$usage
subjectAltName=DNS:$role,DNS:localhost,IP:127.0.0.1
EXT
  openssl x509 -req -in "$tmp/$role.csr" -CA "$out/ca/ca.pem" -CAkey "$out/ca/ca.key" \
    -CAcreateserial -CAserial "$tmp/ca.srl" -sha256 -days "$days" \
    -extfile "$tmp/$role.ext" -out "$d/cert.pem" 2>/dev/null
  openssl verify -CAfile "$out/ca/ca.pem" "$d/cert.pem" >/dev/null

  # The router checks passwords and presents none (it only listens). Hex: nothing that
  # would need escaping in JSON5 or in the dictionary.
  password=""
  if [ "$role" != router ]; then
    password="$(openssl rand -hex 24)"
    printf '%s\n' "$password" >"$d/password"
    printf '%s:%s\n' "$role" "$password" >>"$tmp/usrpwd.txt"
  fi

  template="$here/$role.json5"
  [ -f "$template" ] || { echo "make-certs: missing template $template" >&2; exit 1; }
  {
    echo "// Rendered by deploy/secure/make-certs.sh from $template."
    echo "// It holds the $role's password: keep it as private as key.pem."
    # Comments keep their placeholders, so they still read as the template's.
    sed -e "/^[[:space:]]*\/\//!s|@DIR@|$d|g" -e "/^[[:space:]]*\/\//!s|@PASSWORD@|$password|g" "$template"
  } >"$d/zenoh.json5"
done
cp "$tmp/usrpwd.txt" "$out/router/usrpwd.txt"
# Containers may run as another uid than the one that generated the files (the polyc
# image runs as root, which reads anything; a rootless or userns setup does not):
# certificates are public, keys and passwords stay owner-only.
chmod 644 "$out"/*/ca.pem "$out"/*/cert.pem
chmod 755 "$out" "$out"/*/
echo "make-certs: CA and ${#roles[@]} roles (${roles[*]}) in $out"
