package ofzones

import (
	"bytes"
	"encoding/binary"
	"errors"
	"fmt"
	"os"
	"sort"
	"strings"

	"github.com/miekg/dns"
)

const marker = "; openflame-dns zone "

var errNoMarker = errors.New("not an openflame zone file")

// ofzone is one zone, immutable once built.
type ofzone struct {
	origin string
	names  []string          // owner names, canonical presentation (canonName), canonical order (names[0] == origin)
	index  map[string]uint32 // name -> position in names
	offs   []uint32          // records of names[i] are data[offs[i]:offs[i+1]]
	data   []byte            // per record: type (2), TTL (4), rdata length (2), rdata
	cuts   map[string]bool   // names other than the origin that hold NS: delegations
	serial uint32
	soa    []wrr     // the SOA and its RRSIGs, ready for negative answers
	soaRR  *dns.SOA  // the SOA, for zone transfers
	stamp  fileStamp // the file's mtime and size when it was read
}

// maxZoneBytes bounds what one zone file may hold (the version-1 zone at 100k services is 29 MB).
const maxZoneBytes = 1 << 30

func loadOfZone(path, origin string, stamp fileStamp) (*ofzone, error) {
	st, err := os.Stat(path)
	if err != nil {
		return nil, err
	}
	if st.Size() > maxZoneBytes {
		return nil, fmt.Errorf("%d bytes: over the limit of %d", st.Size(), maxZoneBytes)
	}
	raw, err := os.ReadFile(path)
	if err != nil {
		return nil, err
	}
	oz, err := parseZone(raw, origin, path)
	if err != nil {
		return nil, err
	}
	oz.stamp = stamp
	return oz, nil
}

// parseZone builds a zone from a publisher's file (its first line the marker); origin must be
// canonical (canonName).
func parseZone(raw []byte, origin, path string) (*ofzone, error) {
	if !bytes.HasPrefix(raw, []byte(marker)) {
		return nil, errNoMarker
	}
	zp := dns.NewZoneParser(bytes.NewReader(raw), origin, path)
	zp.SetIncludeAllowed(false)
	owners := map[string][]dns.RR{}
	for rr, ok := zp.Next(); ok; rr, ok = zp.Next() {
		name := canonName(rr.Header().Name)
		if !dns.IsSubDomain(origin, name) {
			return nil, fmt.Errorf("%s is outside the zone", name)
		}
		if rr.Header().Class != dns.ClassINET {
			return nil, fmt.Errorf("%s: class %s, only IN is served", name, dns.ClassToString[rr.Header().Class])
		}
		rr.Header().Name = name
		owners[name] = append(owners[name], rr)
	}
	if err := zp.Err(); err != nil {
		return nil, err
	}
	if _, ok := owners[origin]; !ok {
		return nil, errors.New("no records at the origin")
	}
	oz := &ofzone{origin: origin, index: make(map[string]uint32, len(owners)), cuts: map[string]bool{}}
	oz.names = make([]string, 0, len(owners))
	for n := range owners {
		oz.names = append(oz.names, n)
	}
	sort.Slice(oz.names, func(i, j int) bool { return canonicalCompare(oz.names[i], oz.names[j]) < 0 })
	oz.offs = make([]uint32, 0, len(oz.names)+1)
	buf := make([]byte, 65535+512)
	for i, n := range oz.names {
		oz.index[n] = uint32(i)
		oz.offs = append(oz.offs, uint32(len(oz.data)))
		for _, rr := range owners[n] {
			end, err := dns.PackRR(rr, buf, 0, nil, false)
			if err != nil {
				return nil, fmt.Errorf("%s: %w", rr.String(), err)
			}
			if _, _, err := dns.UnpackRR(buf[:end], 0); err != nil {
				// The parser takes some records it cannot pack whole (an SOA with no rdata):
				// such a record would make every answer holding it unreadable.
				return nil, fmt.Errorf("%s: does not make a valid record: %w", rr.String(), err)
			}
			hl, err := dns.PackDomainName(n, buf[end:], 0, nil, false) // the owner's wire length
			if err != nil || hl+10 > end {
				return nil, fmt.Errorf("%s: bad owner name", n)
			}
			rd := buf[hl+10 : end]
			var h [8]byte
			binary.BigEndian.PutUint16(h[0:], rr.Header().Rrtype)
			binary.BigEndian.PutUint32(h[2:], rr.Header().Ttl)
			binary.BigEndian.PutUint16(h[6:], uint16(len(rd)))
			oz.data = append(oz.data, h[:]...)
			oz.data = append(oz.data, rd...)
			switch x := rr.(type) {
			case *dns.SOA:
				if n == origin {
					oz.serial = x.Serial
					oz.soaRR = x
				}
			case *dns.NS:
				if n != origin {
					oz.cuts[n] = true
				}
			}
		}
		if uint64(len(oz.data)) > 1<<32-1 {
			return nil, errors.New("zone too large")
		}
	}
	oz.offs = append(oz.offs, uint32(len(oz.data)))
	oz.data = append([]byte(nil), oz.data...) // drop the spare capacity of the appends
	oz.soa = oz.rrset(0, dns.TypeSOA, true)
	if len(oz.soa) == 0 || oz.soaRR == nil {
		return nil, errors.New("no SOA at the origin")
	}
	return oz, nil
}

// plainName: the name needs no unescaping (every byte printable ASCII, no backslash), so its
// presentation labels are its wire labels.
func plainName(s string) bool {
	for i := 0; i < len(s); i++ {
		if c := s[i]; c == '\\' || c <= ' ' || c >= 0x7f {
			return false
		}
	}
	return true
}

// canonName is the one presentation of a name that the index uses: fully qualified, ASCII
// letters lowercased in the wire form (RFC 4034 §6.2), escapes as miekg/dns writes them when it
// unpacks a name (\DDD for bytes outside printable ASCII, \. \\ and the other specials), so that
// `\065` and `a` and `A` are one name, as they are on the wire.
func canonName(s string) string {
	if plainName(s) {
		return dns.CanonicalName(s)
	}
	var buf [256]byte
	n, err := dns.PackDomainName(dns.Fqdn(s), buf[:], 0, nil, false)
	if err != nil {
		return dns.CanonicalName(s)
	}
	for i := 0; i < n; {
		l := int(buf[i])
		if l == 0 {
			break
		}
		for j := i + 1; j <= i+l && j < n; j++ {
			if c := buf[j]; c >= 'A' && c <= 'Z' {
				buf[j] = c + 'a' - 'A'
			}
		}
		i += l + 1
	}
	out, _, err := dns.UnpackDomainName(buf[:n], 0)
	if err != nil {
		return dns.CanonicalName(s)
	}
	return out
}

// wireLabels returns the labels of a presentation name as octet strings (escapes decoded),
// leftmost first; the root has none.
func wireLabels(s string) []string {
	var out []string
	var cur []byte
	for i := 0; i < len(s); i++ {
		c := s[i]
		switch {
		case c == '\\' && i+3 < len(s) && isDigit(s[i+1]) && isDigit(s[i+2]) && isDigit(s[i+3]):
			cur = append(cur, byte((int(s[i+1]-'0')*100+int(s[i+2]-'0')*10+int(s[i+3]-'0'))&0xff))
			i += 3
		case c == '\\' && i+1 < len(s):
			cur = append(cur, s[i+1])
			i++
		case c == '.':
			out = append(out, string(cur))
			cur = cur[:0]
		default:
			cur = append(cur, c)
		}
	}
	if len(cur) > 0 {
		out = append(out, string(cur))
	}
	return out
}

func isDigit(c byte) bool { return c >= '0' && c <= '9' }

// canonicalCompare orders two canonical names (canonName) as RFC 4034 §6.1 does: label by label
// from the right, each label as an octet string of its wire form (a shorter one first when it
// is a prefix), a name before the names below it. Names without escapes are compared in place
// (it allocates nothing; it runs about 20 times per NXDOMAIN); a name with an escape is
// compared on its decoded labels, so `\255` sorts after `z` and `\000` before `-`, as on the wire.
func canonicalCompare(a, b string) int {
	if strings.IndexByte(a, '\\') >= 0 || strings.IndexByte(b, '\\') >= 0 {
		return compareLabels(wireLabels(a), wireLabels(b))
	}
	ai, bi := len(a)-1, len(b)-1 // the dot ending the label to read next
	for {
		if ai <= 0 || bi <= 0 {
			switch {
			case ai <= 0 && bi <= 0:
				return 0
			case ai <= 0:
				return -1
			default:
				return 1
			}
		}
		as := strings.LastIndexByte(a[:ai], '.') + 1
		bs := strings.LastIndexByte(b[:bi], '.') + 1
		if c := strings.Compare(a[as:ai], b[bs:bi]); c != 0 {
			return c
		}
		ai, bi = as-1, bs-1
	}
}

func compareLabels(a, b []string) int {
	for i, j := len(a)-1, len(b)-1; ; i, j = i-1, j-1 {
		switch {
		case i < 0 && j < 0:
			return 0
		case i < 0:
			return -1
		case j < 0:
			return 1
		}
		if c := strings.Compare(a[i], b[j]); c != 0 {
			return c
		}
	}
}

// wrr is one record as stored: its owner and type (2), TTL (4), rdata length (2), rdata.
type wrr struct {
	owner string
	rec   []byte
}

func (x wrr) rtype() uint16 { return binary.BigEndian.Uint16(x.rec) }

// covered is the type an RRSIG covers (0 for other types).
func (x wrr) covered() uint16 {
	if x.rtype() != dns.TypeRRSIG || len(x.rec) < 10 {
		return 0
	}
	return binary.BigEndian.Uint16(x.rec[8:])
}

// rrset returns the records of type t at names[i], followed, when do, by the RRSIGs covering t.
func (oz *ofzone) rrset(i uint32, t uint16, do bool) []wrr {
	var out, sigs []wrr
	owner := oz.names[i]
	for off, end := int(oz.offs[i]), int(oz.offs[i+1]); off < end; {
		typ := binary.BigEndian.Uint16(oz.data[off:])
		rdlen := int(binary.BigEndian.Uint16(oz.data[off+6:]))
		rd := off + 8
		rec := oz.data[off : rd+rdlen]
		off = rd + rdlen
		switch {
		case typ == t:
			out = append(out, wrr{owner, rec})
		case do && typ == dns.TypeRRSIG && rdlen >= 2 && binary.BigEndian.Uint16(rec[8:]) == t:
			sigs = append(sigs, wrr{owner, rec})
		}
	}
	return append(out, sigs...)
}

// types lists the types of names[i]'s records (RRSIG included), in the order stored.
func (oz *ofzone) types(i uint32) []uint16 {
	var out []uint16
	for off, end := int(oz.offs[i]), int(oz.offs[i+1]); off < end; {
		typ := binary.BigEndian.Uint16(oz.data[off:])
		rdlen := int(binary.BigEndian.Uint16(oz.data[off+6:]))
		off += 8 + rdlen
		if len(out) == 0 || out[len(out)-1] != typ {
			seen := false
			for _, t := range out {
				seen = seen || t == typ
			}
			if !seen {
				out = append(out, typ)
			}
		}
	}
	return out
}

// successor is the position of the first name after qname in canonical order (len(names) if none).
func (oz *ofzone) successor(qname string) int {
	return sort.Search(len(oz.names), func(i int) bool { return canonicalCompare(oz.names[i], qname) > 0 })
}

// exists: qname owns records or is an empty non-terminal (a name below it owns records).
func (oz *ofzone) exists(qname string) bool {
	if _, ok := oz.index[qname]; ok {
		return true
	}
	s := oz.successor(qname)
	return s < len(oz.names) && dns.IsSubDomain(qname, oz.names[s])
}

func (oz *ofzone) nsecCovering(qname string, do bool) ([]wrr, string) {
	p := oz.successor(qname) - 1
	if p < 0 || !do {
		return nil, ""
	}
	return oz.rrset(uint32(p), dns.TypeNSEC, true), oz.names[p]
}

// glue: A and AAAA records (with their RRSIGs when do) of the NS targets that this zone holds,
// in-domain (under the cut) and sibling (elsewhere in the zone) alike, as NSD and Knot send them.
func (oz *ofzone) glue(ns []wrr, do bool) []wrr {
	var out []wrr
	seen := map[string]bool{}
	for _, rr := range ns {
		if rr.rtype() != dns.TypeNS {
			continue
		}
		target, _, err := dns.UnpackDomainName(rr.rec, 8)
		if err != nil {
			continue
		}
		t := canonName(target)
		if seen[t] || !dns.IsSubDomain(oz.origin, t) {
			continue
		}
		seen[t] = true
		if i, ok := oz.index[t]; ok {
			out = append(out, oz.rrset(i, dns.TypeA, do)...)
			out = append(out, oz.rrset(i, dns.TypeAAAA, do)...)
		}
	}
	return out
}

// all unpacks every record of names[i].
func (oz *ofzone) all(i uint32) []dns.RR {
	var out []dns.RR
	owner := oz.names[i]
	for off, end := int(oz.offs[i]), int(oz.offs[i+1]); off < end; {
		typ := binary.BigEndian.Uint16(oz.data[off:])
		ttl := binary.BigEndian.Uint32(oz.data[off+2:])
		rdlen := int(binary.BigEndian.Uint16(oz.data[off+6:]))
		rd := off + 8
		off = rd + rdlen
		h := dns.RR_Header{Name: owner, Rrtype: typ, Class: dns.ClassINET, Ttl: ttl, Rdlength: uint16(rdlen)}
		if rr, _, err := dns.UnpackRRWithHeader(h, oz.data[:rd+rdlen], rd); err == nil {
			out = append(out, rr)
		}
	}
	return out
}
