package ofzones

import (
	"context"
	"fmt"
	"sort"
	"strings"
	"testing"

	"github.com/coredns/coredns/plugin"
	"github.com/coredns/coredns/plugin/test"
	"github.com/miekg/dns"
)

// A zone as the publisher writes one (header line, compact owners), with NSEC records in
// canonical order over names that need escapes; the RRSIGs are placeholders (nothing here
// validates them: tests/dns/test_differential.py has unbound do that on real signatures).
const origin = "example.org."

func zoneText() string {
	// RFC 4034 §6.1 order, written out: \255 is the largest octet, after z (a text sort puts
	// the backslash before the letters).
	sorted := []string{"example.org.", "d.example.org.", "a.d.example.org.", "z.d.example.org.", "\\255.d.example.org.", "ns1.example.org.", "sub.example.org.", "x.y.example.org."}
	var b strings.Builder
	b.WriteString(marker + "example.org: written by the tests\n$ORIGIN example.org.\n")
	b.WriteString("@ 60 IN SOA ns1.example.org. hostmaster.example.org. 7 300 60 604800 60\n")
	b.WriteString("@ 3600 IN NS ns1.example.org.\n")
	b.WriteString("ns1 3600 IN A 192.0.2.1\nns1 3600 IN AAAA 2001:db8::1\n")
	b.WriteString("sub 3600 IN NS ns1.example.org.\nsub 3600 IN NS ns.sub.example.org.\n")
	b.WriteString("ns.sub 3600 IN A 192.0.2.53\n")
	b.WriteString("d 60 IN TXT \"d\"\na.d 60 IN TXT \"a\"\nz.d 60 IN TXT \"z\"\n\\255.d 60 IN TXT \"255\"\n")
	b.WriteString("x.y 60 IN PTR a.d.example.org.\n")
	for i, n := range sorted {
		next := sorted[(i+1)%len(sorted)]
		b.WriteString(fmt.Sprintf("%s 60 IN NSEC %s A RRSIG NSEC\n", n, next))
		b.WriteString(fmt.Sprintf("%s 60 IN RRSIG NSEC 15 3 60 20300101000000 20200101000000 1 example.org. AAAA\n", n))
	}
	b.WriteString("@ 60 IN RRSIG SOA 15 2 60 20300101000000 20200101000000 1 example.org. AAAA\n")
	b.WriteString("ns1 3600 IN RRSIG A 15 3 3600 20300101000000 20200101000000 1 example.org. " + strings.Repeat("QUFB", 80) + "\n")
	b.WriteString("ns1 3600 IN RRSIG AAAA 15 3 3600 20300101000000 20200101000000 1 example.org. " + strings.Repeat("QUFB", 80) + "\n")
	return b.String()
}

func testZone(t testing.TB) *OfZones {
	t.Helper()
	oz, err := parseZone([]byte(zoneText()), origin, "test")
	if err != nil {
		t.Fatal(err)
	}
	z := New(t.TempDir(), []string{origin}, 0)
	zones := map[string]*ofzone{origin: oz}
	z.zones.Store(&zones)
	return z
}

type recorder struct {
	test.ResponseWriter
	buf []byte
}

func (r *recorder) Write(b []byte) (int, error) {
	r.buf = append([]byte(nil), b...)
	return len(b), nil
}
func (r *recorder) WriteMsg(m *dns.Msg) error {
	b, err := m.Pack()
	r.buf = b
	return err
}

func serve(t testing.TB, z *OfZones, q *dns.Msg, tcp bool) (*dns.Msg, int) {
	t.Helper()
	w := &recorder{ResponseWriter: test.ResponseWriter{TCP: tcp}}
	rc, err := z.ServeDNS(context.Background(), w, q)
	if err != nil {
		t.Fatal(err)
	}
	if w.buf == nil {
		if !plugin.ClientWrite(rc) {
			return nil, 0 // CoreDNS's server writes the error answer (REFUSED outside the zones)
		}
		t.Fatalf("rcode %d and nothing written", rc)
	}
	m := new(dns.Msg)
	if err := m.Unpack(w.buf); err != nil {
		t.Fatalf("answer does not unpack: %v", err)
	}
	return m, len(w.buf)
}

func query(name string, t uint16, do bool, size uint16) *dns.Msg {
	q := new(dns.Msg)
	q.SetQuestion(name, t)
	q.RecursionDesired = false
	if size > 0 {
		q.SetEdns0(size, do)
	}
	return q
}

func TestCanonicalOrderIsOnWireLabels(t *testing.T) {
	// RFC 4034 §6.1's example, in its order, plus escapes that sort differently as text.
	want := []string{
		"example.", "a.example.", "yljkjljk.a.example.", "Z.a.example.", "zABC.a.EXAMPLE.",
		"z.example.", "\\001.z.example.", "*.z.example.", "\\200.z.example.",
		"a\\.b.z.example.", "\\255.z.example.",
	}
	got := append([]string(nil), want...)
	sort.Slice(got, func(i, j int) bool { return canonicalCompare(canonName(got[i]), canonName(got[j])) < 0 })
	// \. is 0x2E, after * (0x2A) and before a (0x61)... as one label "a.b" it sorts as "a" then ".b".
	wantSorted := []string{
		"example.", "a.example.", "yljkjljk.a.example.", "Z.a.example.", "zABC.a.EXAMPLE.",
		"z.example.", "\\001.z.example.", "*.z.example.", "a\\.b.z.example.", "\\200.z.example.", "\\255.z.example.",
	}
	if strings.Join(got, " ") != strings.Join(wantSorted, " ") {
		t.Fatalf("order\n got %v\nwant %v", got, wantSorted)
	}
	if canonName("\\065B.Example.org") != "ab.example.org." {
		t.Fatalf("canonName: %q", canonName("\\065B.Example.org"))
	}
}

func TestNXDOMAINProofCoversEscapedNames(t *testing.T) {
	z := testZone(t)
	for _, name := range []string{"\\254.d.example.org.", "\\000.d.example.org.", "zz.d.example.org.", "\\255\\255.d.example.org."} {
		m, _ := serve(t, z, query(name, dns.TypeA, true, 1232), false)
		if m.Rcode != dns.RcodeNameError {
			t.Fatalf("%s: rcode %s", name, dns.RcodeToString[m.Rcode])
		}
		covered := false
		for _, rr := range m.Ns {
			if n, ok := rr.(*dns.NSEC); ok && covers(n.Hdr.Name, n.NextDomain, name) {
				covered = true
			}
		}
		if !covered {
			t.Fatalf("%s: no NSEC covers it: %v", name, m.Ns)
		}
	}
}

func covers(owner, next, name string) bool {
	c := func(a, b string) int { return canonicalCompare(canonName(a), canonName(b)) }
	if c(owner, next) < 0 {
		return c(owner, name) < 0 && c(name, next) < 0
	}
	return c(name, owner) > 0 || c(name, next) < 0 // the last NSEC wraps to the apex
}

func TestAnyIsOneRRset(t *testing.T) {
	z := testZone(t)
	m, _ := serve(t, z, query(origin, dns.TypeANY, true, 1232), true)
	types := map[uint16]bool{}
	for _, rr := range m.Answer {
		if rr.Header().Rrtype != dns.TypeRRSIG {
			types[rr.Header().Rrtype] = true
		}
	}
	if len(types) != 1 || !types[dns.TypeNS] || len(m.Extra) < 2 {
		t.Fatalf("ANY: %v / %v", m.Answer, m.Extra)
	}
}

func TestTruncationDropsAdditionalSignaturesFirst(t *testing.T) {
	z := testZone(t)
	full, _ := serve(t, z, query(origin, dns.TypeNS, true, 4096), true)
	small, n := serve(t, z, query(origin, dns.TypeNS, true, 512), false)
	if small.Truncated || len(small.Answer) != len(full.Answer) {
		t.Fatalf("NS at 512: TC=%v answer %d of %d", small.Truncated, len(small.Answer), len(full.Answer))
	}
	if n > 512 || len(small.Extra) >= len(full.Extra) {
		t.Fatalf("%d bytes, additional %d of %d", n, len(small.Extra), len(full.Extra))
	}
	for _, rr := range small.Extra {
		if rr.Header().Rrtype == dns.TypeA || rr.Header().Rrtype == dns.TypeAAAA {
			return // the glue stayed, its signatures went
		}
	}
	t.Fatalf("no glue left: %v", small.Extra)
}

func TestUDPSizeIsAtMostTheServers(t *testing.T) {
	if got := udpLimit(query(origin, dns.TypeA, false, 4096)); got != ednsSize {
		t.Fatalf("client 4096: %d", got)
	}
	if got := udpLimit(query(origin, dns.TypeA, false, 100)); got != 512 {
		t.Fatalf("client 100: %d", got)
	}
	if got := udpLimit(query(origin, dns.TypeA, false, 0)); got != 512 {
		t.Fatalf("no EDNS: %d", got)
	}
}

func TestAnswersAreCompressed(t *testing.T) {
	z := testZone(t)
	q := query(origin, dns.TypeNS, true, 4096)
	m, n := serve(t, z, q, true)
	m.Compress = false
	plain, _ := m.Pack()
	m.Compress = true
	packed, _ := m.Pack()
	if n >= len(plain) || n > len(packed)+2 {
		t.Fatalf("%d bytes; miekg/dns: %d uncompressed, %d compressed", n, len(plain), len(packed))
	}
}

func TestReferralCarriesSiblingAndInDomainGlue(t *testing.T) {
	z := testZone(t)
	m, _ := serve(t, z, query("www.sub.example.org.", dns.TypeA, false, 1232), false)
	if m.Authoritative || len(m.Answer) != 0 || len(m.Ns) != 2 {
		t.Fatalf("referral: %v", m)
	}
	glue := map[string]bool{}
	for _, rr := range m.Extra {
		if rr.Header().Rrtype == dns.TypeA || rr.Header().Rrtype == dns.TypeAAAA {
			glue[rr.Header().Name] = true
		}
	}
	if !glue["ns1.example.org."] || !glue["ns.sub.example.org."] {
		t.Fatalf("glue: %v", m.Extra)
	}
}

func TestMalformedQueriesGetFormErr(t *testing.T) {
	z := testZone(t)
	q := query(origin, dns.TypeSOA, false, 1232)
	q.Extra = append(q.Extra, &dns.OPT{Hdr: dns.RR_Header{Name: ".", Rrtype: dns.TypeOPT, Class: 1232}})
	if m, _ := serve(t, z, q, false); m.Rcode != dns.RcodeFormatError {
		t.Fatalf("two OPT: %s", dns.RcodeToString[m.Rcode])
	}
	q = query(origin, dns.TypeSOA, false, 0)
	q.Question = append(q.Question, q.Question[0])
	if m, _ := serve(t, z, q, false); m.Rcode != dns.RcodeFormatError {
		t.Fatalf("two questions: %s", dns.RcodeToString[m.Rcode])
	}
}

func TestNotifyAndIXFRAreNotFormatErrors(t *testing.T) {
	z := testZone(t)
	soa, _ := dns.NewRR(origin + " 60 IN SOA ns1.example.org. h.example.org. 7 300 60 604800 60")
	n := query(origin, dns.TypeSOA, false, 0)
	n.Opcode = dns.OpcodeNotify
	n.Answer = []dns.RR{soa}
	if m, _ := serve(t, z, n, false); m != nil && m.Rcode != dns.RcodeNotImplemented {
		t.Fatalf("NOTIFY: %s", dns.RcodeToString[m.Rcode])
	}
	x := query(origin, dns.TypeIXFR, false, 0)
	x.Ns = []dns.RR{soa}
	if m, _ := serve(t, z, x, true); m != nil && m.Rcode != dns.RcodeRefused {
		t.Fatalf("IXFR: %s", dns.RcodeToString[m.Rcode])
	}
}

func TestCDIsNotCopied(t *testing.T) {
	z := testZone(t)
	q := query(origin, dns.TypeSOA, true, 1232)
	q.CheckingDisabled = true
	if m, _ := serve(t, z, q, false); m.CheckingDisabled || !m.Authoritative {
		t.Fatalf("CD=%v AA=%v", m.CheckingDisabled, m.Authoritative)
	}
}

// BenchmarkServeDNS: a positive answer with DO (timings belong to bench/dns_bench.py; this
// shows allocations per answer: go test -bench . -benchmem).
func BenchmarkServeDNS(b *testing.B) {
	z := testZone(b)
	q := query("ns1.example.org.", dns.TypeA, true, 1232)
	w := &recorder{ResponseWriter: test.ResponseWriter{}}
	b.ReportAllocs()
	for b.Loop() {
		z.ServeDNS(context.Background(), w, q)
	}
}
