#!/bin/sh
# Make a local certificate authority and the certificates of the secured CRAM bus.
#
#   docker/zenoh/make-certs.sh [OUT_DIR] [EXTRA_CLIENT_NAME...]
#
# OUT_DIR (default: docker/zenoh/certs) receives, in PEM:
#
#   ca.pem, ca-key.pem           the CA; every party trusts ca.pem. Keep ca-key.pem off the robot.
#   router.pem, router-key.pem   the router (TLS server): CN cram-router, with the host names
#                                clients connect to as subject alternative names
#   server.pem, server-key.pem   CN cram-server: the web process and the controller
#   drive.pem, drive-key.pem     CN cram-drive: the drive (drive-sim, or the real drive)
#   NAME.pem, NAME-key.pem       one more client certificate, CN NAME, per extra argument
#                                (e.g. an operator's tool; the router's ACL gives an unknown
#                                CN nothing, so edit router-secure.json5 to give it a role)
#
# The router's ACL (router-secure.json5) knows the clients by their certificate's common name:
# only CN cram-server may put on cram/*/joint/command, only CN cram-drive on
# cram/*/joint/state. Anyone who can get a certificate signed by this CA with one of those
# names has that role: guard ca-key.pem.
#
# Environment:
#   CRAM_ROUTER_HOSTS  comma-separated DNS names and IP addresses of the router (default
#                      "router,localhost,127.0.0.1": the compose service name and loopback);
#                      add the address a remote drive uses, e.g. "router,localhost,
#                      127.0.0.1,192.168.1.10,robot-pc.lan". Zenoh checks it on connect.
#   CRAM_CERT_DAYS     validity of the leaf certificates in days (default 825)
#   CRAM_CA_DAYS       validity of the CA in days (default 3650)
#
# Existing files in OUT_DIR are overwritten, except the CA: an existing ca.pem/ca-key.pem is
# reused so that certificates can be added or renewed without re-deploying the CA.
# Needs openssl 1.1.1 or later. Keys are ECDSA P-256 (PKCS#8), which rustls and mbedTLS
# (zenoh-pico) both accept.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
out=${1:-"$here/certs"}
[ $# -gt 0 ] && shift
hosts=${CRAM_ROUTER_HOSTS:-router,localhost,127.0.0.1}
days=${CRAM_CERT_DAYS:-825}
ca_days=${CRAM_CA_DAYS:-3650}

command -v openssl >/dev/null 2>&1 || { echo "make-certs.sh: openssl not found" >&2; exit 1; }
mkdir -p "$out"
umask 077
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [ ! -s "$out/ca.pem" ] || [ ! -s "$out/ca-key.pem" ]; then
    key "$out/ca-key.pem"
    openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days "$ca_days" \
        -subj "/O=CRAM Teleop/CN=CRAM Teleop local CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$out/ca.pem"
    echo "made CA $out/ca.pem"
fi

# sign NAME CN EXTENSIONS: NAME-key.pem and NAME.pem signed by the CA
sign() {
    key "$out/$1-key.pem"
    openssl req -new -key "$out/$1-key.pem" -subj "/O=CRAM Teleop/CN=$2" -out "$tmp/$1.csr"
    printf '%s\n' "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature,keyEncipherment" \
        "authorityKeyIdentifier=keyid" "$3" >"$tmp/$1.ext"
    openssl x509 -req -in "$tmp/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
        -CAcreateserial -CAserial "$tmp/ca.srl" -sha256 -days "$days" \
        -extfile "$tmp/$1.ext" -out "$out/$1.pem" 2>/dev/null
    echo "made $out/$1.pem (CN $2)"
}

# subjectAltName=DNS:router,DNS:localhost,IP:127.0.0.1 from the comma-separated host list
san=""
for h in $(printf '%s' "$hosts" | tr ',' ' '); do
    case "$h" in
        *[!0-9.]*) case "$h" in *:*) entry="IP:$h" ;; *) entry="DNS:$h" ;; esac ;;
        *) entry="IP:$h" ;;
    esac
    san="${san:+$san,}$entry"
done

sign router cram-router "extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
sign server cram-server "extendedKeyUsage=clientAuth
subjectAltName=DNS:cram-server"
sign drive cram-drive "extendedKeyUsage=clientAuth
subjectAltName=DNS:cram-drive"
for name in "$@"; do
    sign "$name" "$name" "extendedKeyUsage=clientAuth
subjectAltName=DNS:$name"
done

chmod 644 "$out"/*.pem
chmod 600 "$out"/*-key.pem
echo "certificates in $out"
