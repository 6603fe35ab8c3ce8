#!/usr/bin/env bash
# Makes the swarm's private CA and a certificate per robot (or router) for the TLS set-up
# (deploy/config/tls.toml + zenoh-tls.json5): mutual authentication, both ends show a
# certificate signed by this CA. ECDSA P-256 keys (PKCS#8 PEM), with openssl.
#   deploy/tls-certs.sh DIR ca                  DIR/ca.pem + DIR/ca-key.pem (keep the key offline)
#   deploy/tls-certs.sh DIR cert NAME [DAYS]    DIR/NAME/{ca.pem,robot.pem,robot-key.pem}
# NAME is the robot id or the router's host name (in the certificate's subject and DNS name).
# Copy DIR/NAME/* to /etc/swarm-agent/tls/ on that machine (key: root:swarm-agent, mode 0640).
set -euo pipefail

usage() { sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
[ $# -ge 2 ] || usage 2
dir="$1"
what="$2"
command -v openssl >/dev/null || { echo "tls-certs.sh: needs openssl (apt-get install openssl)" >&2; exit 1; }
umask 077
mkdir -p "$dir"

case "$what" in
  ca)
    [ $# -eq 2 ] || usage 2
    if [ -e "$dir/ca-key.pem" ]; then
      echo "tls-certs.sh: $dir/ca-key.pem exists; not replacing the swarm's CA" >&2
      exit 1
    fi
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$dir/ca-key.pem"
    openssl req -x509 -new -key "$dir/ca-key.pem" -sha256 -days 3650 -subj "/CN=swarm-agent CA" \
      -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
      -out "$dir/ca.pem"
    echo "tls-certs.sh: CA in $dir/ca.pem (key $dir/ca-key.pem: keep it off the robots)"
    ;;
  cert)
    if [ $# -lt 3 ] || [ $# -gt 4 ]; then usage 2; fi
    name="$3"
    days="${4:-825}"
    [[ "$name" =~ ^[A-Za-z0-9][A-Za-z0-9._-]{0,62}$ ]] || {
      echo "tls-certs.sh: '$name' is not a robot id or host name" >&2
      exit 1
    }
    [[ "$days" =~ ^[0-9]+$ ]] || { echo "tls-certs.sh: DAYS '$days' is not a number" >&2; exit 1; }
    if [ ! -e "$dir/ca.pem" ] || [ ! -e "$dir/ca-key.pem" ]; then
      echo "tls-certs.sh: no CA in $dir; run: $0 $dir ca" >&2
      exit 1
    fi
    out="$dir/$name"
    mkdir -p "$out"
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/robot-key.pem"
    openssl req -new -key "$out/robot-key.pem" -subj "/CN=$name" -out "$out/robot.csr"
    # One certificate both to listen (serverAuth) and to connect (clientAuth).
    printf '%s\n' "basicConstraints=critical,CA:FALSE" \
      "keyUsage=critical,digitalSignature" "extendedKeyUsage=serverAuth,clientAuth" \
      "subjectAltName=DNS:$name" >"$out/ext.cnf"
    openssl x509 -req -in "$out/robot.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca-key.pem" \
      -CAcreateserial -sha256 -days "$days" -extfile "$out/ext.cnf" -out "$out/robot.pem" 2>/dev/null
    rm -f "$out/robot.csr" "$out/ext.cnf"
    cp "$dir/ca.pem" "$out/ca.pem"
    openssl verify -CAfile "$out/ca.pem" -purpose sslserver "$out/robot.pem" >/dev/null
    openssl verify -CAfile "$out/ca.pem" -purpose sslclient "$out/robot.pem" >/dev/null
    echo "tls-certs.sh: $out/robot.pem + robot-key.pem (+ ca.pem), valid $days days"
    ;;
  *) usage 2 ;;
esac
