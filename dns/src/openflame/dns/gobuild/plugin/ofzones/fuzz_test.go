package ofzones

import (
	"testing"

	"github.com/miekg/dns"
)

// FuzzServeDNS: any message that miekg/dns unpacks gets an answer that unpacks, over UDP no
// larger than the size allowed, with the query's ID.
func FuzzServeDNS(f *testing.F) {
	for _, q := range []*dns.Msg{
		query(origin, dns.TypeNS, true, 512),
		query("\\255.d.example.org.", dns.TypeA, true, 1232),
		query("www.sub.example.org.", dns.TypeA, true, 0),
		query("x.y.example.org.", dns.TypeANY, false, 4096),
	} {
		b, _ := q.Pack()
		f.Add(b, false)
	}
	z := testZone(f)
	f.Fuzz(func(t *testing.T, wire []byte, tcp bool) {
		q := new(dns.Msg)
		if q.Unpack(wire) != nil || len(q.Question) == 0 || q.Response {
			return // CoreDNS's server answers these before any plugin
		}
		m, n := serve(t, z, q, tcp)
		if m == nil {
			return
		}
		if m.Id != q.Id {
			t.Fatalf("id %d for %d", m.Id, q.Id)
		}
		if !tcp && n > udpLimit(q) {
			t.Fatalf("%d bytes over UDP, limit %d", n, udpLimit(q))
		}
	})
}

// FuzzParseZone: a zone file of any content is parsed or refused, never a panic; a parsed zone
// answers its own names.
func FuzzParseZone(f *testing.F) {
	f.Add(zoneText())
	f.Add(marker + "x\n@ 60 IN SOA a. b. 1 2 3 4 5\n")
	f.Add(marker + "x\n$ORIGIN example.org.\n\\000\\. 60 IN A 192.0.2.1\n@ 60 IN SOA a. b. 1 2 3 4 5\n")
	f.Fuzz(func(t *testing.T, text string) {
		oz, err := parseZone([]byte(text), origin, "fuzz")
		if err != nil {
			return
		}
		z := New("", []string{origin}, 0)
		zones := map[string]*ofzone{origin: oz}
		z.zones.Store(&zones)
		for i, name := range oz.names {
			if i > 20 {
				break
			}
			for _, qt := range []uint16{dns.TypeA, dns.TypeANY, dns.TypeNS} {
				serve(t, z, query(name, qt, true, 512), false)
			}
		}
	})
}
