#!/usr/bin/env bash
# Certificates for TLS / mTLS between drones, ground station and the field router (openssl).
#
#   bash deploy/make_certs.sh OUT_DIR ROUTER_HOST [CLIENT ...]
#   e.g. bash deploy/make_certs.sh /etc/drone-fleet/certs fieldlaptop.local uav-01 uav-02 ground
#
# Writes OUT_DIR/ca.pem + ca.key (keep ca.key off the drones), router.pem + router.key for
# ROUTER_HOST (subjectAltName: that name, localhost and 127.0.0.1; an IP address works too), and
# CLIENT.pem + CLIENT.key per client with CN = CLIENT (the ACL's cert_common_names). EC P-256
# keys, SHA-256, valid 825 days. Existing files are never overwritten.
#
# Router:  field-router --listen tls/0.0.0.0:7448 --tls-root-ca ca.pem --tls-cert router.pem --tls-key router.key --mtls
# Drone:   drone-agent run ... --connect tls/ROUTER_HOST:7448 --tls-root-ca ca.pem --tls-cert uav-01.pem --tls-key uav-01.key --mtls
set -euo pipefail

if [[ $# -lt 2 ]]; then
    sed -n '2,12p' "$0" >&2
    exit 2
fi
out=$1
router_host=$2
shift 2
days=825
mkdir -p "$out"
chmod 700 "$out"
cd "$out"

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; chmod 600 "$1"; }

if [[ ! -e ca.pem ]]; then
    newkey ca.key
    openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/CN=drone-fleet CA" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" -out ca.pem
fi

# sign NAME CN SAN EKU
sign() {
    local name=$1 cn=$2 san=$3 eku=$4
    if [[ -e "$name.pem" ]]; then
        echo "keeping existing $out/$name.pem" >&2
        return
    fi
    newkey "$name.key"
    openssl req -new -key "$name.key" -subj "/CN=$cn" -out "$name.csr"
    printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=%s\nsubjectAltName=%s\n' \
        "$eku" "$san" > "$name.ext"
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 -days "$days" \
        -extfile "$name.ext" -out "$name.pem" 2>/dev/null
    rm -f "$name.csr" "$name.ext"
}

if [[ $router_host =~ ^[0-9.]+$ ]]; then host_san="IP:$router_host"; else host_san="DNS:$router_host"; fi
sign router "$router_host" "$host_san,DNS:localhost,IP:127.0.0.1" "serverAuth,clientAuth"
for client in "$@"; do
    if [[ ! $client =~ ^[a-z0-9_-]{1,32}$ ]]; then
        echo "expected a client name of 1-32 characters from [a-z0-9_-], got '$client'" >&2
        exit 2
    fi
    sign "$client" "$client" "DNS:$client" "clientAuth"
done
rm -f ca.srl
echo "certificates in $out: ca.pem router.pem $(printf '%s.pem ' "$@")"
