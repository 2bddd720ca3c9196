#!/usr/bin/env bash
# Make TEST certificates for the TLS + user/password + ACL example (never use them for real).
#
#   deploy/tls-acl/make-certs.sh [OUT_DIR [EXTRA_CLIENT...]]      (default: deploy/tls-acl/certs)
#
# Writes a throw-away CA (ca.pem, ca-key.pem) and, signed by it, one certificate + key per
# process: router (server: SAN localhost, 127.0.0.1) and the clients edge-1, edge-2 (one per edge
# replica), sim, agent0..agent2, plus any EXTRA_CLIENT names given after OUT_DIR
# (CN = the name the router's ACL matches on). Keys are created 0600. Needs openssl >= 1.1.1.
set -euo pipefail

OUT="${1:-$(dirname "$0")/certs}"
DAYS="${DAYS:-30}"
CLIENTS=(edge-1 edge-2 sim agent0 agent1 agent2 "${@:2}")

command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }
mkdir -p "$OUT"
umask 077
cd "$OUT"

openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days "$DAYS" \
    -keyout ca-key.pem -out ca.pem -subj "/CN=heform test CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    2>/dev/null

issue() {  # issue NAME EXTENDED_KEY_USAGE [SUBJECT_ALT_NAMES]
    local name="$1" eku="$2" san="${3:-DNS:$1}"
    openssl req -newkey rsa:2048 -nodes -sha256 -keyout "$name-key.pem" -out "$name.csr" \
        -subj "/CN=$name" 2>/dev/null
    openssl x509 -req -sha256 -days "$DAYS" -in "$name.csr" -CA ca.pem -CAkey ca-key.pem \
        -CAcreateserial -out "$name.pem" -extfile <(printf '%s\n' \
            "basicConstraints=critical,CA:FALSE" \
            "keyUsage=critical,digitalSignature,keyEncipherment" \
            "extendedKeyUsage=$eku" \
            "subjectAltName=$san") 2>/dev/null
    rm -f "$name.csr"
}

issue router serverAuth,clientAuth "DNS:localhost,IP:127.0.0.1"
for c in "${CLIENTS[@]}"; do
    issue "$c" clientAuth
done
rm -f ca.srl
chmod 644 ./*.pem
chmod 600 ./*-key.pem  # (umask 077 already made them 0600; certificates are public)
echo "test certificates in $OUT: ca.pem router.pem ${CLIENTS[*]/%/.pem}"
