// dohfront: DNS over HTTPS (RFC 8484) with CORS, so that browsers can query the zones.
//
// CoreDNS's own https:// server blocks (v1.15.0) set no CORS headers and refuse the OPTIONS
// preflight, so a web page on another origin cannot read their answers. This plugin runs an
// HTTP(S) server of its own beside the DNS listener, answers GET (?dns=base64url) and POST
// (application/dns-message) on /dns-query with the CORS headers a browser needs, answers the
// preflight, and forwards each query as wire format to CoreDNS's own listener (UDP; TCP when the
// answer is truncated). It adds no Go module: every import is already in the build.
//
//	dohfront {
//	    listen   127.0.0.1:8443
//	    upstream 127.0.0.1:53
//	    tls      cert.pem key.pem      # omit for plain HTTP (behind a TLS proxy, or loopback)
//	    origins  https://app.example   # or * (default: the zones are public data)
//	}
package dohfront

import (
	"context"
	"crypto/tls"
	"encoding/base64"
	"errors"
	"fmt"
	"io"
	"net"
	"net/http"
	"strconv"
	"strings"
	"time"

	"github.com/coredns/coredns/plugin"
	"github.com/miekg/dns"
)

const (
	dohPath    = "/dns-query"
	dohMaxWire = 65535
	dohMime    = "application/dns-message"
)

type dohFront struct {
	listen, upstream, cert, key string
	origins                     map[string]bool // nil: any origin
	udp, tcp                    *dns.Client
	srv                         *http.Server
}

func (f *dohFront) start() error {
	ln, err := net.Listen("tcp", f.listen)
	if err != nil {
		return plugin.Error("dohfront", err)
	}
	f.srv = &http.Server{
		Handler:           f,
		ReadHeaderTimeout: 5 * time.Second,
		ReadTimeout:       10 * time.Second,
		WriteTimeout:      10 * time.Second,
		IdleTimeout:       60 * time.Second,
		MaxHeaderBytes:    16 << 10,
	}
	if f.cert != "" {
		pair, err := tls.LoadX509KeyPair(f.cert, f.key)
		if err != nil {
			ln.Close()
			return plugin.Error("dohfront", fmt.Errorf("tls: %v", err))
		}
		f.srv.TLSConfig = &tls.Config{Certificates: []tls.Certificate{pair}, MinVersion: tls.VersionTLS12, NextProtos: []string{"h2", "http/1.1"}}
		go f.srv.ServeTLS(ln, "", "")
	} else {
		go f.srv.Serve(ln)
	}
	return nil
}

func (f *dohFront) stop() error {
	if f.srv == nil {
		return nil
	}
	ctx, cancel := context.WithTimeout(context.Background(), 2*time.Second)
	defer cancel()
	return f.srv.Shutdown(ctx)
}

// allow sets the CORS headers; false means the origin is not allowed.
func (f *dohFront) allow(w http.ResponseWriter, r *http.Request) bool {
	h := w.Header()
	h.Add("Vary", "Origin")
	origin := r.Header.Get("Origin")
	if origin == "" {
		return true // not a cross-origin browser request
	}
	switch {
	case f.origins == nil:
		h.Set("Access-Control-Allow-Origin", "*")
	case f.origins[origin]:
		h.Set("Access-Control-Allow-Origin", origin)
	default:
		return false
	}
	h.Set("Access-Control-Expose-Headers", "Content-Type, Content-Length, Cache-Control")
	return true
}

func (f *dohFront) ServeHTTP(w http.ResponseWriter, r *http.Request) {
	// Every answer, refusals and preflights included: no content sniffing (docs/security.md, "Headers").
	w.Header().Set("X-Content-Type-Options", "nosniff")
	if r.URL.Path != dohPath {
		http.Error(w, "not found: DoH is at "+dohPath, http.StatusNotFound)
		return
	}
	if !f.allow(w, r) {
		http.Error(w, "origin not allowed", http.StatusForbidden)
		return
	}
	var wire []byte
	switch r.Method {
	case http.MethodOptions:
		h := w.Header()
		h.Set("Access-Control-Allow-Methods", "GET, POST, OPTIONS")
		h.Set("Access-Control-Allow-Headers", "Content-Type, Accept")
		h.Set("Access-Control-Max-Age", "86400")
		w.WriteHeader(http.StatusNoContent)
		return
	case http.MethodGet:
		q := r.URL.Query().Get("dns")
		if q == "" || len(q) > 2*dohMaxWire {
			http.Error(w, "GET needs ?dns=<base64url DNS message>", http.StatusBadRequest)
			return
		}
		b, err := base64.RawURLEncoding.DecodeString(strings.TrimRight(q, "="))
		if err != nil {
			http.Error(w, "dns parameter is not base64url", http.StatusBadRequest)
			return
		}
		wire = b
	case http.MethodPost:
		ct := strings.TrimSpace(strings.Split(r.Header.Get("Content-Type"), ";")[0])
		if !strings.EqualFold(ct, dohMime) {
			http.Error(w, "POST needs Content-Type: "+dohMime, http.StatusUnsupportedMediaType)
			return
		}
		b, err := io.ReadAll(http.MaxBytesReader(w, r.Body, dohMaxWire))
		if err != nil {
			var tooBig *http.MaxBytesError
			if errors.As(err, &tooBig) {
				http.Error(w, "DNS message larger than 65535 bytes", http.StatusRequestEntityTooLarge)
			} else {
				http.Error(w, "cannot read the body", http.StatusBadRequest)
			}
			return
		}
		wire = b
	default:
		w.Header().Set("Allow", "GET, POST, OPTIONS")
		http.Error(w, "method not allowed", http.StatusMethodNotAllowed)
		return
	}
	if len(wire) > dohMaxWire {
		http.Error(w, "DNS message larger than 65535 bytes", http.StatusRequestEntityTooLarge)
		return
	}
	q := new(dns.Msg)
	if err := q.Unpack(wire); err != nil || len(q.Question) != 1 || q.Response {
		http.Error(w, "not a DNS query with one question", http.StatusBadRequest)
		return
	}
	resp, _, err := f.udp.Exchange(q, f.upstream)
	if err == nil && resp.Truncated {
		resp, _, err = f.tcp.Exchange(q, f.upstream)
	}
	if err != nil {
		http.Error(w, "upstream DNS did not answer", http.StatusBadGateway)
		return
	}
	out, err := resp.Pack()
	if err != nil {
		http.Error(w, "cannot pack the answer", http.StatusBadGateway)
		return
	}
	h := w.Header()
	h.Set("Content-Type", dohMime)
	h.Set("Content-Length", strconv.Itoa(len(out)))
	h.Set("Cache-Control", "max-age="+strconv.FormatUint(uint64(cacheTTL(resp)), 10))
	w.WriteHeader(http.StatusOK)
	w.Write(out)
}

// cacheTTL is how long an HTTP cache may keep the answer (RFC 8484 §5.1): the smallest TTL of
// the answer, or for a negative answer min(SOA TTL, SOA MINIMUM) (RFC 2308); 0 for errors.
func cacheTTL(m *dns.Msg) uint32 {
	if m.Rcode != dns.RcodeSuccess && m.Rcode != dns.RcodeNameError {
		return 0
	}
	var ttl uint32
	found := false
	for _, rr := range m.Answer {
		if !found || rr.Header().Ttl < ttl {
			ttl, found = rr.Header().Ttl, true
		}
	}
	if found {
		return ttl
	}
	for _, rr := range m.Ns {
		if soa, ok := rr.(*dns.SOA); ok {
			if soa.Minttl < soa.Hdr.Ttl {
				return soa.Minttl
			}
			return soa.Hdr.Ttl
		}
	}
	return 0
}
