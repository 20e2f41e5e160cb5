package ofzones

import (
	"github.com/coredns/coredns/plugin/transfer"
	"github.com/miekg/dns"
)

// Transfer implements transfer.Transferer: AXFR of one zone (IXFR answers with the SOA alone when
// the secondary is current, otherwise falls back to AXFR).
func (z *OfZones) Transfer(zone string, serial uint32) (<-chan []dns.RR, error) {
	oz := (*z.zones.Load())[dns.CanonicalName(zone)]
	if oz == nil {
		return nil, transfer.ErrNotAuthoritative
	}
	ch := make(chan []dns.RR)
	go func() {
		defer close(ch)
		soa := oz.soaRR
		if serial != 0 && serial == oz.serial {
			ch <- []dns.RR{soa}
			return
		}
		ch <- []dns.RR{soa}
		for i := range oz.names {
			var rrs []dns.RR
			for _, rr := range oz.all(uint32(i)) {
				if i == 0 && rr.Header().Rrtype == dns.TypeSOA {
					continue
				}
				rrs = append(rrs, rr)
			}
			if len(rrs) > 0 {
				ch <- rrs
			}
		}
		ch <- []dns.RR{soa}
	}()
	return ch, nil
}
