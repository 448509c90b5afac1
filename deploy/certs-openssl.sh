#!/bin/sh
# The same certificates as `tclfleet deploy certs`, with openssl only (ECDSA P-256, SHA-256).
#   deploy/certs-openssl.sh OUT ROUTER_NAME "DNS:hub.lan,IP:10.0.0.1" [CLIENT_CN ...]
# writes OUT/ca.{pem,key}, OUT/router-ROUTER_NAME.{pem,key}, OUT/client-CLIENT_CN.{pem,key}
# (localhost and 127.0.0.1 are always in the router's subjectAltName; keys are 0600).
set -eu
out=$1; router=$2; san=$3; shift 3
umask 077
mkdir -p "$out"
cd "$out"
ext=$(mktemp)
trap 'rm -f "$ext" ./*.csr ./*.srl' EXIT
if [ ! -f ca.key ]; then
  openssl ecparam -name prime256v1 -genkey -noout | openssl pkcs8 -topk8 -nocrypt -out ca.key
  openssl req -x509 -new -key ca.key -sha256 -days 3650 -subj "/CN=tclfleet CA" -out ca.pem \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" -addext "keyUsage=critical,keyCertSign,cRLSign,digitalSignature"
fi
issue() {  # issue STEM CN EXTENSIONS
  openssl ecparam -name prime256v1 -genkey -noout | openssl pkcs8 -topk8 -nocrypt -out "$1.key"
  openssl req -new -key "$1.key" -subj "/CN=$2" -out "$1.csr"
  printf '%s\n' "$3" > "$ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 -days 825 -extfile "$ext" -out "$1.pem"
  chmod 600 "$1.key"; chmod 644 "$1.pem"
}
issue "router-$router" "router-$router" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=DNS:localhost,IP:127.0.0.1${san:+,$san}"
for cn in "$@"; do
  issue "client-$cn" "$cn" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
done
chmod 644 ca.pem
rm -f ./*.csr ./*.srl
echo "wrote CA, router-$router and $# client certificate(s) in $PWD"
