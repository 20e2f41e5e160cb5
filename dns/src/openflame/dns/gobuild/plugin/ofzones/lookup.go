package ofzones

import (
	"context"

	"github.com/coredns/coredns/plugin"
	"github.com/coredns/coredns/request"
	"github.com/miekg/dns"
)

// zoneFor finds the zone to answer qname from: the longest origin that qname is at or under; for
// DS at a child zone's origin, the parent's zone, which holds the DS.
func zoneFor(zones map[string]*ofzone, qname string, qtype uint16) *ofzone {
	name := qname
	for {
		if oz, ok := zones[name]; ok {
			if qtype == dns.TypeDS && name == qname {
				if i, end := dns.NextLabel(name, 0); !end {
					if parent := zoneFor(zones, name[i:], 0); parent != nil {
						return parent
					}
				}
			}
			return oz
		}
		i, end := dns.NextLabel(name, 0)
		if end {
			return nil
		}
		name = name[i:]
	}
}

// ServeDNS implements plugin.Handler.
func (z *OfZones) ServeDNS(ctx context.Context, w dns.ResponseWriter, r *dns.Msg) (int, error) {
	state := request.Request{W: w, Req: r}
	qname := canonName(state.Name())
	qtype := state.QType()
	oz := zoneFor(*z.zones.Load(), qname, qtype)
	if oz == nil {
		if z.Next == nil {
			return dns.RcodeRefused, nil // under the block's zone, but no zone file for it
		}
		return plugin.NextOrFailure(z.Name(), z.Next, ctx, w, r)
	}
	tcp := state.Proto() == "tcp"
	rep := reply{aa: true}
	switch {
	case r.Opcode != dns.OpcodeQuery: // NOTIFY to a primary included (it carries an SOA)
		rep = reply{rcode: dns.RcodeNotImplemented}
	case qtype == dns.TypeAXFR || qtype == dns.TypeIXFR: // an IXFR carries an SOA in authority
		rep = reply{rcode: dns.RcodeRefused} // the transfer plugin, when configured, answered before us
	case malformed(r):
		rep = reply{rcode: dns.RcodeFormatError}
	default:
		oz.answer(&rep, qname, qtype, state.Do())
	}
	buf := packReply(r, qname, &rep, tcp)
	if z.logged { // the log plugin learns the rcode and flags only from WriteMsg
		m := new(dns.Msg)
		if err := m.Unpack(buf); err == nil {
			w.WriteMsg(m)
			return dns.RcodeSuccess, nil
		}
	}
	w.Write(buf)
	return dns.RcodeSuccess, nil
}

// malformed: what RFC 1035 and RFC 6891 make a format error that gets past CoreDNS's server:
// more than one question, more than one OPT record (RFC 6891 §6.1.1), an OPT record outside the
// additional section or with an owner other than the root (§6.1.2), records in the answer or
// authority section of a query.
func malformed(r *dns.Msg) bool {
	if len(r.Question) != 1 || len(r.Answer) != 0 || len(r.Ns) != 0 {
		return true
	}
	opts := 0
	for _, rr := range r.Extra {
		if rr.Header().Rrtype == dns.TypeOPT {
			opts++
			if rr.Header().Name != "." {
				return true
			}
		}
	}
	return opts > 1
}

// reply is an answer being built: records are referred to where the zone stores them.
type reply struct {
	aa                bool
	rcode             int
	answer, ns, extra []wrr
	glueNeeded        string // a referral: the cut, whose in-domain glue must fit (RFC 9471)
}

// answerAny answers QTYPE ANY with one RRset (RFC 8482 §4.1), over UDP and TCP alike: the one
// of the lowest type number at the name (RRSIG aside), with its RRSIGs when do, and for NS its
// glue, as Knot does; NSD also sends one RRset (the first in its zone file). It returns false
// when the name has none (NODATA).
func (oz *ofzone) answerAny(m *reply, i uint32, do bool) bool {
	best := uint16(0)
	for _, t := range oz.types(i) {
		if t != dns.TypeRRSIG && (best == 0 || t < best) {
			best = t
		}
	}
	if best == 0 {
		return false
	}
	m.answer = oz.rrset(i, best, do)
	if best == dns.TypeNS {
		m.extra = oz.glue(m.answer, do)
	}
	return true
}

func (oz *ofzone) answer(m *reply, qname string, qtype uint16, do bool) {
	// A zone cut at or above qname (below the origin) makes a referral, except the DS at the cut.
	if len(oz.cuts) > 0 {
		for name := qname; name != oz.origin; {
			if oz.cuts[name] && (name != qname || qtype != dns.TypeDS) {
				i := oz.index[name]
				m.aa = false
				m.ns = oz.rrset(i, dns.TypeNS, false)
				if do {
					if ds := oz.rrset(i, dns.TypeDS, true); len(ds) > 0 {
						m.ns = append(m.ns, ds...)
					} else {
						m.ns = append(m.ns, oz.rrset(i, dns.TypeNSEC, true)...)
					}
				}
				m.extra = oz.glue(m.ns, do) // sibling glue is the zone's own data, signed
				m.glueNeeded = name
				return
			}
			i, end := dns.NextLabel(name, 0)
			if end {
				break
			}
			name = name[i:]
		}
	}
	if i, ok := oz.index[qname]; ok {
		if qtype == dns.TypeANY {
			if oz.answerAny(m, i, do) {
				return
			}
		} else if rrs := oz.rrset(i, qtype, do); len(rrs) > 0 {
			m.answer = rrs
			if qtype == dns.TypeNS {
				m.extra = oz.glue(rrs, do)
			}
			return
		}
		m.ns = oz.soaFor(do)
		if do {
			m.ns = append(m.ns, oz.rrset(i, dns.TypeNSEC, true)...)
		}
		return
	}
	s := oz.successor(qname)
	ent := s < len(oz.names) && dns.IsSubDomain(qname, oz.names[s])
	m.ns = oz.soaFor(do)
	if !ent {
		m.rcode = dns.RcodeNameError
	}
	if !do {
		return
	}
	deny, denyName := oz.nsecCovering(qname, true)
	m.ns = append(m.ns, deny...)
	if ent {
		return
	}
	// The closest encloser's wildcard does not exist either.
	ce := qname
	for ce != oz.origin {
		i, end := dns.NextLabel(ce, 0)
		if end {
			break
		}
		ce = ce[i:]
		if oz.exists(ce) {
			break
		}
	}
	if wild, wildName := oz.nsecCovering("*."+ce, true); wildName != denyName {
		m.ns = append(m.ns, wild...)
	}
}

func (oz *ofzone) soaFor(do bool) []wrr {
	// A new slice with room for the proofs: answers append to it, and oz.soa is shared.
	n := len(oz.soa)
	if !do {
		n = 1
	}
	return append(make([]wrr, 0, n+4), oz.soa[:n]...)
}
