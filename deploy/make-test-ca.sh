#!/usr/bin/env bash
# A throwaway certificate authority and one certificate per process of a swarm, for tests and for
# trying TLS out. For a real deployment use your own PKI; this layout is what the configs expect.
#
#   deploy/make-test-ca.sh DIR [ROBOTS]          (ROBOTS defaults to 20: r00 .. r19)
#   EXTRA_SAN="DNS:host1,IP:10.0.0.5" deploy/make-test-ca.sh DIR 20
#
# It writes, under DIR:
#   ca.pem, ca-key.pem                 the CA (keep ca-key.pem off the robots)
#   <name>/cert.pem, <name>/key.pem    for world, router, watch and r00, r01, ...: common name <name>
#   rogue-ca.pem, rogue-ca-key.pem     a second, unrelated CA
#   intruder/cert.pem, key.pem         signed by the rogue CA and calling itself "world": a forged identity
#
# Every leaf certificate names DNS:localhost, IP:127.0.0.1, DNS:<name> and $EXTRA_SAN as subject
# alternative names. Zenoh checks the listener's name against the endpoint a peer connects to
# (transport/link/tls/verify_name_on_connect, on by default), so put every host name or address
# that others dial in EXTRA_SAN.
#
# Idempotent: an existing CA is reused and a certificate that still verifies against its CA is
# kept. No prompts. ECDSA P-256 keys (PKCS#8), valid 30 days.
set -euo pipefail

if [[ $# -lt 1 || $# -gt 2 || "$1" == -* ]]; then
    echo "usage: $0 DIR [ROBOTS]" >&2
    exit 2
fi
dir=$1
robots=${2:-20}
if ! [[ "$robots" =~ ^[0-9]+$ ]] || ((robots < 1 || robots > 10000)); then
    echo "$0: ROBOTS must be an integer from 1 to 10000, got '$robots'" >&2
    exit 2
fi
days=30
mkdir -p "$dir"
umask 077

# robot ids as swarm/wire.py writes them: r + the index, zero-padded to the width of the last index (at least 2)
last=$((robots - 1))
width=${#last}
((width < 2)) && width=2

make_ca() { # make_ca NAME SUBJECT: a self-signed CA, unless it exists
    local name=$1 subject=$2
    [[ -s "$dir/$name.pem" && -s "$dir/$name-key.pem" ]] && return 0
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$dir/$name-key.pem"
    openssl req -x509 -new -key "$dir/$name-key.pem" -sha256 -days "$days" -subj "$subject" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$dir/$name.pem"
}

make_leaf() { # make_leaf FOLDER COMMON_NAME CA: key and certificate in DIR/FOLDER, signed by CA
    local out="$dir/$1" cn=$2 ca=$3
    if [[ -s "$out/cert.pem" && -s "$out/key.pem" ]] &&
        openssl verify -CAfile "$dir/$ca.pem" "$out/cert.pem" >/dev/null 2>&1; then
        return 0
    fi
    mkdir -p "$out"
    local ext="$out/ext.cnf"
    printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
        "extendedKeyUsage=serverAuth,clientAuth" \
        "subjectAltName=DNS:localhost,IP:127.0.0.1,DNS:$cn${EXTRA_SAN:+,$EXTRA_SAN}" >"$ext"
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/key.pem"
    openssl req -new -key "$out/key.pem" -subj "/CN=$cn" -out "$out/req.csr"
    openssl x509 -req -in "$out/req.csr" -CA "$dir/$ca.pem" -CAkey "$dir/$ca-key.pem" -CAcreateserial \
        -days "$days" -sha256 -extfile "$ext" -out "$out/cert.pem" 2>/dev/null
    rm -f "$out/req.csr" "$ext"
    chmod 644 "$out/cert.pem"
}

make_ca ca "/CN=asico swarm test CA"
make_ca rogue-ca "/CN=rogue CA"
chmod 644 "$dir/ca.pem" "$dir/rogue-ca.pem"
for name in world router watch; do
    make_leaf "$name" "$name" ca
done
for ((i = 0; i < robots; i++)); do
    id=$(printf 'r%0*d' "$width" "$i")
    make_leaf "$id" "$id" ca
done
make_leaf intruder world rogue-ca
echo "$dir: ca.pem; world, router, watch, r$(printf '%0*d' "$width" 0)..r$(printf '%0*d' "$width" "$last"); intruder (CN world, rogue CA)"
