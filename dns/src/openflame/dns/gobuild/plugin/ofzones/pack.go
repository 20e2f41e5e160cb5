package ofzones

import (
	"encoding/binary"

	"github.com/miekg/dns"
)

// ednsSize is the UDP payload size advertised in answers (DNS flag day 2020), and the largest
// answer sent over UDP whatever the client offers: min(client, server), at least 512.
const ednsSize = 1232

// optLen is the size of the OPT record the answers carry (root owner, no options).
const optLen = 11

// udpLimit is the largest answer to send over UDP for query r.
func udpLimit(r *dns.Msg) int {
	opt := r.IsEdns0()
	if opt == nil {
		return dns.MinMsgSize
	}
	return max(dns.MinMsgSize, min(int(opt.UDPSize()), ednsSize))
}

// packer writes a message with name compression (RFC 1035 §4.1.4): owner names everywhere, and
// the names in the rdata of the types RFC 3597 §4 lets be compressed (NS, PTR, CNAME, SOA, MX);
// never in RRSIG, NSEC or SRV (RFC 4034 §3.1.7, §4.1.1; RFC 2782).
type packer struct {
	qname string // the question's name (canonName), written at offset 12
	buf   []byte
	comp  []compEntry // where each name suffix written so far starts, for pointers to it
}

type compEntry struct {
	off, n int // a name written at buf[off:] (labels, then 0 or a pointer), n bytes uncompressed
}

// mark and reset let a record that does not fit be taken back.
type mark struct{ buf, comp int }

func (p *packer) mark() mark   { return mark{len(p.buf), len(p.comp)} }
func (p *packer) reset(m mark) { p.buf, p.comp = p.buf[:m.buf], p.comp[:m.comp] }
func (p *packer) size() int    { return len(p.buf) }

func lowerASCII(c byte) byte {
	if c >= 'A' && c <= 'Z' {
		return c + 'a' - 'A'
	}
	return c
}

// equalAt: the name written at buf[off:] (following its pointers) is suffix (an uncompressed
// wire name), ASCII case aside.
func (p *packer) equalAt(off int, suffix []byte) bool {
	i := 0
	for hops := 0; hops < 64; {
		l := int(p.buf[off])
		if l&0xC0 == 0xC0 {
			off = int(binary.BigEndian.Uint16(p.buf[off:]) & 0x3FFF)
			hops++
			continue
		}
		if i >= len(suffix) || suffix[i] != byte(l) {
			return false
		}
		if l == 0 {
			return i == len(suffix)-1
		}
		for j := 1; j <= l; j++ {
			if lowerASCII(p.buf[off+j]) != lowerASCII(suffix[i+j]) {
				return false
			}
		}
		i += l + 1
		off += l + 1
	}
	return false
}

// name appends wire (an uncompressed wire name), compressed against the names written before;
// its suffixes become targets for the names after it.
func (p *packer) name(wire []byte, compress bool) {
	for i := 0; i < len(wire); {
		l := int(wire[i])
		if l == 0 {
			break
		}
		suffix := wire[i:]
		if compress {
			for _, e := range p.comp {
				if e.n == len(suffix) && p.equalAt(e.off, suffix) {
					p.buf = append(p.buf, 0xC0|byte(e.off>>8), byte(e.off))
					return
				}
			}
		}
		if len(p.buf) < 0x3FFF {
			p.comp = append(p.comp, compEntry{len(p.buf), len(suffix)})
		}
		p.buf = append(p.buf, wire[i:i+l+1]...)
		i += l + 1
	}
	p.buf = append(p.buf, 0)
}

// wireName is the wire form of a name in the index's presentation (canonName).
func wireName(scratch []byte, name string) []byte {
	scratch = scratch[:0]
	if !plainName(name) {
		var tmp [256]byte
		if n, err := dns.PackDomainName(dns.Fqdn(name), tmp[:], 0, nil, false); err == nil {
			return append(scratch, tmp[:n]...)
		}
	}
	for len(name) > 0 && name != "." {
		i := 0
		for i < len(name) && name[i] != '.' {
			i++
		}
		scratch = append(scratch, byte(i))
		scratch = append(scratch, name[:i]...)
		if i == len(name) {
			break
		}
		name = name[i+1:]
	}
	return append(scratch, 0)
}

// nameLen is the length of the uncompressed wire name at the start of b (0 if malformed).
func nameLen(b []byte) int {
	for i := 0; i < len(b); {
		l := int(b[i])
		if l == 0 {
			return i + 1
		}
		if l&0xC0 != 0 {
			return 0
		}
		i += l + 1
	}
	return 0
}

// record appends one stored record with its owner (a pointer to the question when it is the
// question's name, as most answers' records are).
func (p *packer) record(x wrr, scratch []byte) {
	if p.qname != "" && x.owner == p.qname {
		p.buf = append(p.buf, 0xC0, 12)
	} else {
		p.name(wireName(scratch, x.owner), true)
	}
	typ := x.rtype()
	p.buf = append(p.buf, x.rec[0], x.rec[1], 0, byte(dns.ClassINET))
	p.buf = append(p.buf, x.rec[2:6]...) // TTL
	rd := x.rec[8:]
	lenAt := len(p.buf)
	p.buf = append(p.buf, 0, 0)
	start := len(p.buf)
	switch typ {
	case dns.TypeNS, dns.TypePTR, dns.TypeCNAME:
		if n := nameLen(rd); n == len(rd) {
			p.name(rd, true)
			break
		}
		p.buf = append(p.buf, rd...)
	case dns.TypeMX:
		if len(rd) > 2 && nameLen(rd[2:]) == len(rd)-2 {
			p.buf = append(p.buf, rd[:2]...)
			p.name(rd[2:], true)
			break
		}
		p.buf = append(p.buf, rd...)
	case dns.TypeSOA:
		n1 := nameLen(rd)
		n2 := 0
		if n1 > 0 {
			n2 = nameLen(rd[n1:])
		}
		if n1 > 0 && n2 > 0 && n1+n2+20 == len(rd) {
			p.name(rd[:n1], true)
			p.name(rd[n1:n1+n2], true)
			p.buf = append(p.buf, rd[n1+n2:]...)
			break
		}
		p.buf = append(p.buf, rd...)
	default:
		p.buf = append(p.buf, rd...)
	}
	binary.BigEndian.PutUint16(p.buf[lenAt:], uint16(len(p.buf)-start))
}

// packReply writes the answer's wire form directly from the stored records: the question as
// asked, then the sections, names compressed, and an OPT record when the query had one. Over UDP
// the answer is at most udpLimit bytes (512 without EDNS). What does not fit, in order:
// signatures of the additional section's records, then those records (neither sets TC: RFC 4035
// §3.1.1, RFC 1035 §7.1), except the in-domain glue of a referral (RFC 9471 §3); anything of the
// answer and authority sections, or that glue, sets TC and the answer goes with the question
// alone (the client asks again over TCP).
func packReply(r *dns.Msg, qname string, rep *reply, tcp bool) []byte {
	opt := r.IsEdns0()
	limit := dns.MaxMsgSize
	if !tcp {
		limit = udpLimit(r)
	}
	reserve := 0
	if opt != nil && rep.rcode != dns.RcodeFormatError {
		reserve = optLen
	}
	p := &packer{buf: make([]byte, 12, 512), comp: make([]compEntry, 0, 16)}
	var scratch [256]byte
	qd := 0
	if len(r.Question) > 0 {
		q := r.Question[0]
		p.name(wireName(scratch[:], q.Name), false)
		p.qname = qname
		p.buf = binary.BigEndian.AppendUint16(p.buf, q.Qtype)
		p.buf = binary.BigEndian.AppendUint16(p.buf, q.Qclass)
		qd = 1
	}
	qend := p.mark()
	for _, x := range rep.answer {
		p.record(x, scratch[:])
	}
	for _, x := range rep.ns {
		p.record(x, scratch[:])
	}
	counts := [3]int{len(rep.answer), len(rep.ns), 0}
	tc := p.size()+reserve > limit
	if !tc && len(rep.extra) > 0 {
		// The additional section: records without their signatures first, whole RRsets (owner
		// and type), then the signatures of the RRsets that went in.
		type set struct {
			owner string
			typ   uint16
		}
		in := map[set]bool{}
		for i := 0; i < len(rep.extra); {
			j := i
			s := set{rep.extra[i].owner, rep.extra[i].rtype()}
			if s.typ == dns.TypeRRSIG {
				i++
				continue
			}
			m := p.mark()
			for j < len(rep.extra) && rep.extra[j].owner == s.owner && rep.extra[j].rtype() == s.typ {
				p.record(rep.extra[j], scratch[:])
				j++
			}
			if p.size()+reserve > limit {
				p.reset(m)
				if rep.glueNeeded != "" && dns.IsSubDomain(rep.glueNeeded, s.owner) {
					tc = true
					break
				}
			} else {
				in[s] = true
				counts[2] += j - i
			}
			i = j
		}
		if !tc {
			for _, x := range rep.extra {
				if c := x.covered(); c != 0 && in[set{x.owner, c}] {
					m := p.mark()
					p.record(x, scratch[:])
					if p.size()+reserve > limit {
						p.reset(m)
					} else {
						counts[2]++
					}
				}
			}
		}
	}
	if tc {
		p.reset(qend)
		counts = [3]int{}
	}
	arcount := counts[2]
	if reserve > 0 {
		var ttl uint32
		if opt.Do() {
			ttl = 1 << 15
		}
		p.buf = append(p.buf, 0)
		p.buf = binary.BigEndian.AppendUint16(p.buf, dns.TypeOPT)
		p.buf = binary.BigEndian.AppendUint16(p.buf, ednsSize)
		p.buf = binary.BigEndian.AppendUint32(p.buf, ttl)
		p.buf = binary.BigEndian.AppendUint16(p.buf, 0)
		arcount++
	}
	flags := uint16(1<<15) | uint16(r.Opcode&0xF)<<11 | uint16(rep.rcode&0xF)
	if rep.aa {
		flags |= 1 << 10
	}
	if tc {
		flags |= 1 << 9
	}
	if r.RecursionDesired {
		flags |= 1 << 8
	}
	// CD is not copied: RFC 4035 §3.1.6 (an authoritative server SHOULD clear it), as NSD and Knot.
	buf := p.buf
	binary.BigEndian.PutUint16(buf[0:], r.Id)
	binary.BigEndian.PutUint16(buf[2:], flags)
	binary.BigEndian.PutUint16(buf[4:], uint16(qd))
	binary.BigEndian.PutUint16(buf[6:], uint16(counts[0]))
	binary.BigEndian.PutUint16(buf[8:], uint16(counts[1]))
	binary.BigEndian.PutUint16(buf[10:], uint16(arcount))
	return buf
}
