package dohfront

import (
	"net/http"
	"net/http/httptest"
	"strings"
	"testing"

	"github.com/coredns/caddy"
	"github.com/miekg/dns"
)

func TestSetupNeedsListenAndUpstream(t *testing.T) {
	for _, bad := range []string{
		"dohfront",
		"dohfront {\n listen 127.0.0.1:8443\n}",
		"dohfront {\n listen nonsense\n upstream 127.0.0.1:53\n}",
		"dohfront {\n bogus 1\n}",
	} {
		if err := setupDoHFront(caddy.NewTestController("dns", bad)); err == nil {
			t.Errorf("accepted %q", bad)
		}
	}
}

func TestCORSAndRefusals(t *testing.T) {
	f := &dohFront{origins: map[string]bool{"https://app.example": true}}
	cases := []struct {
		method, origin, ctype string
		want                  int
	}{
		{http.MethodOptions, "https://app.example", "", http.StatusNoContent},
		{http.MethodOptions, "https://evil.example", "", http.StatusForbidden},
		{http.MethodPut, "", "", http.StatusMethodNotAllowed},
		{http.MethodPost, "", "text/plain", http.StatusUnsupportedMediaType},
		{http.MethodGet, "", "", http.StatusBadRequest},
	}
	for _, c := range cases {
		r := httptest.NewRequest(c.method, "/dns-query", strings.NewReader(""))
		if c.origin != "" {
			r.Header.Set("Origin", c.origin)
		}
		if c.ctype != "" {
			r.Header.Set("Content-Type", c.ctype)
		}
		w := httptest.NewRecorder()
		f.ServeHTTP(w, r)
		if w.Code != c.want {
			t.Errorf("%s from %q (%s): %d, want %d", c.method, c.origin, c.ctype, w.Code, c.want)
		}
		if c.want == http.StatusNoContent && w.Header().Get("Access-Control-Allow-Origin") != c.origin {
			t.Errorf("preflight: Access-Control-Allow-Origin %q", w.Header().Get("Access-Control-Allow-Origin"))
		}
	}
}

func TestCacheTTLIsTheSmallestOrTheNegativeTTL(t *testing.T) {
	m := new(dns.Msg)
	a1, _ := dns.NewRR("x. 300 IN A 192.0.2.1")
	a2, _ := dns.NewRR("x. 60 IN A 192.0.2.2")
	m.Answer = []dns.RR{a1, a2}
	if got := cacheTTL(m); got != 60 {
		t.Fatalf("answer: %d", got)
	}
	soa, _ := dns.NewRR("x. 3600 IN SOA a. b. 1 2 3 4 30")
	m = &dns.Msg{Ns: []dns.RR{soa}}
	m.Rcode = dns.RcodeNameError
	if got := cacheTTL(m); got != 30 {
		t.Fatalf("NXDOMAIN: %d", got)
	}
	m.Rcode = dns.RcodeServerFailure
	if got := cacheTTL(m); got != 0 {
		t.Fatalf("SERVFAIL: %d", got)
	}
}
